"""Input pipeline throughput: samples/s of decode + resize + normalise + batch.

    python -m benchmarks.bench_pipeline [--out results.json] [--tasks 4] [--frames 40] [--batches 30]

Writes a dataset of 480×270 PNGs (smooth gradients plus noise, so PNG decoding costs what a real
frame costs) in the reference layout to a temporary folder, then times the grain pipeline at
256×256 with 0 and 2 workers. The goal on a 2-core machine: >= 150 samples/s with 2 workers.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def write_dataset(root: Path, tasks: int, frames: int) -> None:
    import cv2

    from jparking import geometry
    from tests._datasets import arc_poses

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:270, 0:480]
    base = np.stack([xx * 255 // 480, yy * 255 // 270, (xx + yy) * 255 // 750], -1).astype(np.int16)
    for t in range(tasks):
        tdir = root / "train" / "s0" / f"task{t}_right"
        for folder in (*geometry.CAMERA_FOLDERS, "measurements"):
            (tdir / folder).mkdir(parents=True)
        (tdir / "camera_config_right_hand.json").write_text(json.dumps(geometry.REFERENCE_CAMERA_CONFIG))
        for f, p in enumerate(arc_poses(frames, 1.0, 2.0, 0.0, -60.0)):
            rec = dict(zip(("x", "y", "z", "roll", "yaw", "pitch"), map(float, p)))
            (tdir / "measurements" / f"{f:04d}.json").write_text(json.dumps(rec))
            for folder in geometry.CAMERA_FOLDERS:
                img = np.clip(base + rng.integers(-12, 12, base.shape), 0, 255).astype(np.uint8)
                cv2.imwrite(str(tdir / folder / f"{f:04d}.png"), img)


def measure(samples, workers: int, batch: int, batches: int) -> float:
    from jparking.config import DataConfig
    from jparking.data.pipeline import make_iterator, make_spec

    cfg = DataConfig(image_size=(256, 256), num_workers=workers, prefetch_buffer=2)
    spec = make_spec(len(samples), batch, 100)
    it = make_iterator(samples, cfg, spec, seed=0)
    for _ in range(3):  # warm-up: worker start, first decodes
        next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t0
    it.close()
    return batches * batch / dt


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--tasks", type=int, default=4)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--batches", type=int, default=20)
    args = ap.parse_args(argv)
    from jparking.config import DataConfig
    from jparking.data.reader import scan_split

    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(Path(tmp), args.tasks, args.frames)
        samples, _ = scan_split(tmp, "train", DataConfig())
        res = {f"pipeline_samples_per_s_{w}_workers": round(measure(samples, w, args.batch, args.batches), 1)
               for w in (0, 2)}
    res.update(image_size="256x256", source_png="480x270", batch=args.batch)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    main()
