"""Surround-view renderer throughput: frames (4 cameras) per second, JSON out.

    python -m benchmarks.bench_renderer [--frames 200] [--size 480 270] [--processes 1 2]
                                        [--generate 0] [--out results.json]

Each process renders `--frames` frames along expert paths of six worlds (A/B/C, ground and
underground), one `Renderer` per world built before the clock starts. With P processes (one
OpenCV thread each) the figure is the sum of their rates: what the dataset writer gets with
P workers. A single process also reports the split between the textured planes and the boxes,
and the one-off cost of building a renderer (textures and rays). `--generate N` also times
`generate_dataset` writing N training tasks with 2 workers at `--size` (PNGs included).
Goal: >= 50 frames/s of 4×480×270 on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

WORLDS = [(11, "A", "ground"), (12, "B", "ground"), (13, "C", "ground"),
          (21, "A", "underground"), (22, "B", "underground"), (23, "C", "underground")]


def _setup(size):
    from jparking.config import SimConfig
    from jparking.sim import expert
    from jparking.sim.renderer import Renderer
    from jparking.sim.scene import generate_scene

    cfg = SimConfig()
    out, init_s = [], []
    for seed, st, kind in WORLDS:
        scene = generate_scene(seed, st, cfg, kind=kind)
        rng = np.random.default_rng(seed)
        path = None
        while path is None:
            path = expert.plan_reverse_in(scene, expert.sample_start(scene, rng, cfg), cfg, rng=rng)
        t0 = time.perf_counter()
        r = Renderer(scene, render_size=tuple(size))
        init_s.append(time.perf_counter() - t0)
        out.append((r, path))
    return out, float(np.mean(init_s))


def _render(worlds, frames: int):
    poses = [(r, p[int(k * (len(p) - 1) / max(frames // len(worlds) - 1, 1))])
             for r, p in worlds for k in range(max(frames // len(worlds), 1))]
    t0, c0 = time.perf_counter(), time.process_time()
    for r, pose in poses:
        r.render(pose)
    return len(poses), time.perf_counter() - t0, time.process_time() - c0


def _process(args):
    size, frames, threads = args
    import cv2

    cv2.setNumThreads(threads)
    worlds, _ = _setup(size)
    _render(worlds, len(worlds))  # warm-up
    return _render(worlds, frames)


def _split(worlds, frames: int) -> dict:
    """Seconds per frame in the plane lookups vs the boxes (monkey-patched timer)."""
    from jparking.sim import renderer as R

    spent = {"boxes": 0.0}
    orig = R.Renderer._draw_boxes

    def timed(self, *a):
        t = time.perf_counter()
        orig(self, *a)
        spent["boxes"] += time.perf_counter() - t

    R.Renderer._draw_boxes = timed
    try:
        n, wall, _ = _render(worlds, frames)
    finally:
        R.Renderer._draw_boxes = orig
    return {"boxes_ms": 1e3 * spent["boxes"] / n, "planes_and_rest_ms": 1e3 * (wall - spent["boxes"]) / n}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=200, help="frames per process")
    p.add_argument("--size", type=int, nargs=2, default=(480, 270), metavar=("W", "H"))
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    p.add_argument("--generate", type=int, default=0, help="also time writing this many tasks")
    p.add_argument("--out", help="write the JSON here too")
    args = p.parse_args(argv)

    import cv2

    res = {"size": list(args.size), "cameras": 4, "cpu_count": os.cpu_count(), "machine": platform.machine(),
           "opencv": cv2.__version__, "numpy": np.__version__, "worlds": len(WORLDS), "runs": []}
    worlds, init_s = _setup(args.size)
    res["renderer_init_s"] = init_s
    _render(worlds, len(worlds))
    res["split_1proc"] = _split(worlds, min(args.frames, 60))
    ctx = mp.get_context("spawn")
    for procs in args.processes:
        threads = cv2.getNumThreads() if procs == 1 else 1
        if procs == 1:
            runs = [_process((args.size, args.frames, threads))]
        else:
            with ctx.Pool(procs) as pool:
                runs = pool.map(_process, [(args.size, args.frames, threads)] * procs)
        fps = sum(n / wall for n, wall, _ in runs)
        cpu_ms = 1e3 * sum(cpu for _, _, cpu in runs) / sum(n for n, _, _ in runs)
        res["runs"].append({"processes": procs, "opencv_threads": threads, "frames_per_s": fps,
                            "cpu_ms_per_frame": cpu_ms})
    if args.generate:
        from jparking.config import SimConfig
        from jparking.sim.generate import generate_dataset

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            tasks = generate_dataset(tmp, args.generate, 0, seed=0, workers=2,
                                     sim_cfg=SimConfig(render_size=tuple(args.size)), progress=False)
            wall = time.perf_counter() - t0
            frames = sum(len(os.listdir(os.path.join(t, "measurements"))) for t in tasks)
            size = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
        res["generate"] = {"tasks": len(tasks), "frames": frames, "seconds": wall, "tasks_per_min": 60 * len(tasks) / wall,
                           "frames_per_s": frames / wall, "mb_per_task": size / len(tasks) / 2**20}
    res["goal_frames_per_s"] = 50
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    sys.exit(main())
