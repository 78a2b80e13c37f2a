"""Training throughput: samples/s of the jitted train step (forward, backward, Adam update).

    python -m benchmarks.bench_train [--config configs/tiny.yaml] [--batch 16] [--steps 5] [--out r.json]
    python -m benchmarks.bench_train --config C --batch 1 --steps 6 --against model.dtype=bfloat16

Random weights and a synthetic batch with the reference rig's cameras (so the splat spreads
points as real data does) and random labels for the depth and BEV losses a config turns on, the
batch resident on the device: this is the step the training loop runs, without the input
pipeline (benchmarks/bench_pipeline.py measures that). Reports the compile time, the median step
time over --steps runs after one warm-up step, the step's XLA scratch buffer (`xla_temp_gb`) and
the process's peak resident memory (`peak_rss_gb`, 10⁹ bytes; the compiler's freed memory is
handed back before the first step, as the training loop does).

`--against KEY=VALUE` (repeatable) compares two variants fairly on a machine whose speed drifts
(here: ±10% between runs minutes apart): the base config (with --set) and the same plus the
--against overrides are compiled in one process and their steps alternate, A B B A ..., so both
see the same machine; it reports both medians and B's speed-up over A.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from jparking.hostmem import release_free_memory


def synthetic_batch(cfg, batch: int, rng: np.random.Generator) -> dict:
    from jparking import geometry, tokens

    h, w = cfg.data.image_size
    k, v2c, _ = geometry.camera_matrices(geometry.REFERENCE_CAMERA_CONFIG, (h, w))
    pts = np.cumsum(rng.normal(-0.3, 0.1, (batch, cfg.data.num_points, 2)), axis=1).astype(np.float32)
    seq = np.stack([tokens.make_sequence(p, cfg.data.num_points, token_nums=cfg.data.token_nums,
                                         xy_max=cfg.data.xy_max) for p in pts])
    return {
        "images": rng.normal(size=(batch, 4, h, w, 3)).astype(np.float32),
        "intrinsics": np.broadcast_to(k, (batch, 4, 3, 3)).astype(np.float32),
        "extrinsics": np.broadcast_to(v2c, (batch, 4, 4, 4)).astype(np.float32),
        "target": pts[:, -1].copy(),
        # the parked heading (read by model.target_shape: oriented), here the last segment's
        "target_yaw": np.arctan2(*(pts[:, -1] - pts[:, -2]).T[::-1]).astype(np.float32),
        "tokens": seq.astype(np.int32),
        "points": pts,
        "num_points": np.full((batch,), cfg.data.num_points, np.int32),
    }


def supervision_targets(cfg, model, state, batch: dict, rng: np.random.Generator) -> dict:
    """Random labels for the auxiliary losses the config turns on, shaped as the network's
    outputs they score: depth_gt (metres along each feature cell's ray, within model.d_bound)
    for train.depth_weight, bev_gt (class per BEV cell) for train.bev_seg_weight."""
    out = {}
    if cfg.train.depth_weight <= 0 and cfg.train.bev_seg_weight <= 0:
        return out
    variables = {"params": state.params, "batch_stats": state.batch_stats}  # arrays or their shapes
    shapes = jax.eval_shape(lambda v, b: model.apply(v, b, train=False), variables, batch)
    if cfg.train.depth_weight > 0:
        lo, hi, _ = cfg.model.d_bound
        out["depth_gt"] = rng.uniform(lo, hi, shapes["depth_logits"].shape[:-1]).astype(np.float32)
    if cfg.train.bev_seg_weight > 0:
        out["bev_gt"] = rng.integers(0, shapes["bev_logits"].shape[-1], shapes["bev_logits"].shape[:-1]).astype(np.int32)
    return out


def build(config: str, batch: int, sets=()):
    """(jitted train step compiled for `batch`, a fresh state, a synthetic batch, compile seconds)."""
    from jparking.config import load_config
    from jparking.models import ParkingModel
    from jparking.train.optim import make_optimizer, schedule_values
    from jparking.train.state import initial_state
    from jparking.train.trainer import make_train_step

    cfg = load_config(config, [f"train.batch_size={batch}", *sets])
    model = ParkingModel(cfg)
    state = initial_state(cfg, make_optimizer(cfg.train, 100))  # the state a run starts from
    b = synthetic_batch(cfg, batch, np.random.default_rng(0))
    b = jax.device_put({**b, **supervision_targets(cfg, model, state, b, np.random.default_rng(1))})
    schedule = jax.device_put(schedule_values(cfg.train, 100))
    step, seconds = compile_step(make_train_step(cfg, model), state, b, schedule)
    release_free_memory()  # as the training loop does after compiling its step (jparking/hostmem.py)
    return step, state, b, seconds


def compile_step(train_step, state, batch, schedule):
    """(`train_step` jitted with the state donated and compiled for these arguments, as a function
    of (state, batch) with `schedule` bound; compile seconds). The function's `compiled` is the
    compiled program, whose memory analysis the summary reports."""
    t0 = time.perf_counter()
    compiled = jax.jit(train_step, donate_argnums=0).lower(state, batch, schedule).compile()
    seconds = time.perf_counter() - t0

    def step(state, batch):
        return compiled(state, batch, schedule)

    step.compiled = compiled
    return step, seconds


def alternate(runs, rounds: int) -> list[list[float]]:
    """Seconds of each of `runs` (zero-argument callables that block until done) over `rounds`
    rounds, after one warm-up call each; the order reverses every round (A B, B A, ...), so
    drift in the machine's speed falls on every run alike."""
    for run in runs:
        run()
    times = [[] for _ in runs]
    for r in range(rounds):
        order = range(len(runs)) if r % 2 == 0 else reversed(range(len(runs)))
        for i in order:
            t = time.perf_counter()
            runs[i]()
            times[i].append(time.perf_counter() - t)
    return times


class _Stepper:
    """Runs the donated train step in place, keeping the new state and the last metrics."""

    def __init__(self, step, state, batch):
        self.step, self.state, self.batch, self.metrics = step, state, batch, None

    def __call__(self):
        self.state, self.metrics = self.step(self.state, self.batch)
        jax.block_until_ready(self.metrics)


def _summary(config, batch, compile_s, times, metrics, step) -> dict:
    med = statistics.median(times)
    return {"config": config, "batch": batch, "compile_s": round(compile_s, 1), "step_s": round(med, 4),
            "samples_per_s": round(batch / med, 2), "backend": jax.default_backend(),
            "device": str(jax.devices()[0].device_kind), "loss": float(metrics["loss"]),
            # XLA's scratch buffer for one step (activations kept for the backward pass, gradients)
            "xla_temp_gb": round(step.compiled.memory_analysis().temp_size_in_bytes / 1e9, 3),
            # the whole process's peak resident memory so far (Linux reports it in KiB)
            "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9, 3)}


def measure(config: str, batch: int, steps: int, sets=()) -> dict:
    step, state, b, compile_s = build(config, batch, sets)
    run = _Stepper(step, state, b)
    (times,) = alternate([run], steps)
    return _summary(config, batch, compile_s, times, run.metrics, step)


def compare(config: str, batch: int, steps: int, sets=(), against=()) -> dict:
    """Variant A (config + sets) against B (config + sets + against), alternating steps."""
    variants = [list(sets), [*sets, *against]]
    runs, compile_s = [], []
    for overrides in variants:
        step, state, batch_arrays, seconds = build(config, batch, overrides)
        runs.append(_Stepper(step, state, batch_arrays))
        compile_s.append(seconds)
    times = alternate(runs, steps)
    res_a, res_b = ({**_summary(config, batch, c, t, r.metrics, r.step), "sets": v}
                    for c, t, r, v in zip(compile_s, times, runs, variants))
    return {"a": res_a, "b": res_b, "speedup_b_over_a": round(res_a["step_s"] / res_b["step_s"], 3),
            "step_s_a": [round(t, 4) for t in times[0]], "step_s_b": [round(t, 4) for t in times[1]]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/tiny.yaml")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--against", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="time a second variant with these overrides too, steps alternating")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error(f"--steps {args.steps}: expected at least 1")
    if args.against:
        res = compare(args.config, args.batch, args.steps, args.set, args.against)
    else:
        res = measure(args.config, args.batch, args.steps, args.set)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    main()
