"""The training loop against its parts: does the host keep the devices busy?

    python -m benchmarks.bench_loop [--config configs/tiny.yaml] [--steps 40] [--out r.json]

On one generated dataset (the simulator's, at 96x54), three figures in steps/s:
- loop: `train_and_evaluate` itself (input pipeline with its worker processes, DeviceFeed, the
  jitted step, metrics at log steps), from its metrics.jsonl after the first log interval
  (which includes compiling);
- feed only: the same input pipeline and DeviceFeed, no step: how fast the host can supply;
- step only: the jitted step on one batch resident on the device (benchmarks/bench_train.py).
A loop that overlaps feeding with computing runs near min(feed, step); one that waits on the
host between steps near 1 / (1/feed + 1/step). And the host side of the images per sample:
nearest resize to uint8 (what the pipeline sends now; the model normalises on the device)
against resize + ImageNet normalisation to float32 on the host, with the bytes each sends.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path



def _dataset(root: Path, tasks: int) -> Path:
    from jparking.config import SimConfig
    from jparking.sim.generate import generate_dataset

    generate_dataset(root, tasks, 1, seed=3, scenes=("A", "B", "C"), workers=2,
                     sim_cfg=SimConfig(render_size=(96, 54)), progress=False)
    return root


def _cfg(config: str, steps: int, workers: int, sets=()):
    from jparking.config import load_config

    return load_config(config, [f"data.num_workers={workers}", "train.val_every_epochs=1000",
                                "train.log_every_steps=5", f"train.epochs={max(steps, 50)}", *sets])


def loop_steps_per_s(cfg, data: Path, steps: int) -> float:
    from jparking.train.trainer import train_and_evaluate

    with tempfile.TemporaryDirectory() as wd:
        train_and_evaluate(cfg, wd, str(data), max_steps=steps)
        recs = [json.loads(line) for line in (Path(wd) / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in recs if r.get("kind") == "train"][1:]  # the first compiles
    return statistics.median(rates) / cfg.train.batch_size


def feed_steps_per_s(cfg, data: Path, steps: int) -> float:
    import jax

    from jparking.data.pipeline import make_iterator, make_spec
    from jparking.data.reader import scan_split
    from jparking.train.trainer import DeviceFeed

    samples, _ = scan_split(data, cfg.data.train_split, cfg.data)
    spec = make_spec(len(samples), cfg.train.batch_size, cfg.train.epochs)
    it = make_iterator(samples, cfg.data, spec, seed=0)
    feed = DeviceFeed(it, jax.device_put, cfg.train.device_prefetch, steps + 5)
    for _ in range(5):  # worker start, first decodes
        jax.block_until_ready(feed.next())
    t0 = time.perf_counter()
    for _ in range(steps):
        batch = feed.next()
        feed.fill()
    jax.block_until_ready(batch)
    dt = time.perf_counter() - t0
    it.close()
    return steps / dt


def step_steps_per_s(config: str, batch: int, steps: int) -> float:
    import jax

    from benchmarks.bench_train import build

    step, state, b, _ = build(config, batch)
    state, m = step(state, b)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = step(state, b)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    return 1.0 / statistics.median(times)


def image_host_cost(data: Path, cfg, n: int = 60) -> dict:
    """Per sample (4 cameras): host milliseconds and bytes sent, uint8 against float32."""
    import cv2

    from jparking.data.reader import scan_split
    from jparking.data.transforms import preprocess_images, resize_images

    samples, _ = scan_split(data, cfg.data.train_split, cfg.data)
    decoded = [[cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB) for p in s.image_paths] for s in samples[:n]]
    out = {}
    for name, fn in (("uint8", resize_images), ("float32", preprocess_images)):
        fn(decoded[0], cfg.data)
        t0 = time.perf_counter()
        arrays = [fn(imgs, cfg.data) for imgs in decoded]
        out[name] = {"ms_per_sample": 1e3 * (time.perf_counter() - t0) / len(decoded),
                     "bytes_per_sample": int(arrays[0].nbytes)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/tiny.yaml")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2, help="input worker processes")
    ap.add_argument("--tasks", type=int, default=6)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        data = _dataset(Path(tmp), args.tasks)
        cfg = _cfg(args.config, args.steps, args.workers)
        result = {
            "benchmark": "loop", "config": args.config, "batch": cfg.train.batch_size,
            "image_size": list(cfg.data.image_size), "workers": args.workers, "steps": args.steps,
            "cpu": platform.processor() or platform.machine(),
            "step_only_steps_per_s": step_steps_per_s(args.config, cfg.train.batch_size, 10),
            "feed_only_steps_per_s": feed_steps_per_s(cfg, data, args.steps),
            "loop_steps_per_s": loop_steps_per_s(cfg, data, args.steps),
            "images": image_host_cost(data, cfg),
        }
    s, f = result["step_only_steps_per_s"], result["feed_only_steps_per_s"]
    result["overlapped_bound_steps_per_s"] = min(s, f)
    result["serial_bound_steps_per_s"] = 1.0 / (1.0 / s + 1.0 / f)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
