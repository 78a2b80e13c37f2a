"""Model benchmarks, JSON out: plan latency, cached vs uncached decoding, splat vs sort+cumsum.

    python -m benchmarks.bench_model --config configs/parkinge2e.yaml [--repeats 10] [--out bench.json]
    python -m benchmarks.bench_model --only splat,decode          # skip the (slow to compile) plan

Every figure is the median wall time over `--repeats` runs after one warm-up (compile) run, in
milliseconds, with random weights. Decoding is forced to all 60 tokens (EOS logit suppressed) so
cached and uncached do the same work. The splat case is the reference's: 4 cameras × 48 depth
bins × 32 × 32 pixels = 196,608 points × 64 channels into 200 × 200 cells, batch 1.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jparking import geometry as geo
from jparking.config import load_config
from jparking.models import ParkingModel, greedy_decode, init_variables, make_plan_fn
from jparking.models.lift_splat import splat
from jparking.models.trajectory_decoder import memory_from_fused


def timed(fn, *args, repeats: int) -> dict:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times),
            "first_call_s": first, "repeats": repeats}


def sort_cumsum_pool(feats_pc, ids_p, inside_p, num_cells):
    """LSS's pooling: sort points by cell, cumulative sum, differences at run ends, then a
    scatter of unique cells (fixed-size form, jit-able)."""
    ranks = jnp.where(inside_p, ids_p, num_cells)
    order = jnp.argsort(ranks)
    r, f = ranks[order], feats_pc[order].astype(jnp.float32)
    cs = jnp.cumsum(f, axis=0)
    is_last = jnp.concatenate([r[1:] != r[:-1], jnp.array([True])])
    pos = jnp.arange(r.shape[0])
    last_pos = jnp.where(is_last, pos, -1)
    prev_last = jax.lax.cummax(jnp.concatenate([jnp.array([-1]), last_pos[:-1]]))
    run = cs - jnp.where((prev_last >= 0)[:, None], cs[jnp.maximum(prev_last, 0)], 0.0)
    dest = jnp.where(is_last & (r < num_cells), r, num_cells)
    return jnp.zeros((num_cells, f.shape[1]), jnp.float32).at[dest].set(run, mode="drop")


def bench_splat(repeats: int) -> dict:
    rng = np.random.default_rng(0)
    n, c, cells = 4 * 48 * 32 * 32, 64, 200 * 200
    feats = jnp.asarray(rng.normal(size=(n, c)), jnp.float32)
    # points from a forward-looking camera spread: ~70% inside the grid
    ids = jnp.asarray(rng.integers(0, cells, size=n), jnp.int32)
    inside = jnp.asarray(rng.uniform(size=n) < 0.7)
    w = jnp.asarray(rng.normal(size=(cells, c)), jnp.float32)
    fwd_s = jax.jit(lambda f: splat(f, ids, inside, cells))
    fwd_c = jax.jit(lambda f: sort_cumsum_pool(f, ids, inside, cells))
    err = float(jnp.max(jnp.abs(fwd_s(feats) - fwd_c(feats))))
    grad_s = jax.jit(jax.grad(lambda f: jnp.sum(splat(f, ids, inside, cells) * w)))
    grad_c = jax.jit(jax.grad(lambda f: jnp.sum(sort_cumsum_pool(f, ids, inside, cells) * w)))
    return {"points": n, "channels": c, "cells": cells, "max_abs_diff": err,
            "scatter_add_forward": timed(fwd_s, feats, repeats=repeats),
            "sort_cumsum_forward": timed(fwd_c, feats, repeats=repeats),
            "scatter_add_forward_backward": timed(grad_s, feats, repeats=repeats),
            "sort_cumsum_forward_backward": timed(grad_c, feats, repeats=repeats)}


def bench_decode(cfg, variables, repeats: int) -> dict:
    m = cfg.model
    params = jax.tree.map(lambda x: x, variables["params"])
    bias = params["trajectory_decoder"]["output"]["bias"]
    params["trajectory_decoder"]["output"]["bias"] = bias.at[cfg.data.eos].set(-1e9)  # decode all 60
    v = {"params": params}
    rng = np.random.default_rng(0)
    fused = jnp.asarray(rng.normal(size=(1, m.bev_encoder_size // 16, m.bev_encoder_size // 16,
                                          m.fused_channels)), jnp.float32)
    memory = memory_from_fused(fused, m.memory_layout)
    out = {}
    for name, cache in (("cached", True), ("uncached", False)):
        fn = jax.jit(lambda v, mem, c=cache: greedy_decode(v, cfg, mem, use_cache=c, return_logits=False).tokens)
        out[name] = timed(fn, v, memory, repeats=repeats)
    cached = jax.jit(lambda v, mem: greedy_decode(v, cfg, mem, use_cache=True))(v, memory)
    uncached = jax.jit(lambda v, mem: greedy_decode(v, cfg, mem, use_cache=False))(v, memory)
    out["tokens"] = int(cached.steps)
    out["same_tokens"] = bool(jnp.all(cached.tokens == uncached.tokens))
    return out


def bench_plan(cfg, variables, repeats: int) -> dict:
    d = cfg.data
    ks, v2c, _ = geo.camera_matrices(geo.REFERENCE_CAMERA_CONFIG, tuple(d.image_size))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.normal(size=(1, 4, *d.image_size, 3)), jnp.float32)
    k = jnp.asarray(ks[None], jnp.float32)
    e = jnp.asarray(v2c[None], jnp.float32)
    target = jnp.array([[-4.0, 2.5]], jnp.float32)
    model = ParkingModel(cfg)
    encode = jax.jit(lambda v, *a: model.apply(v, *a, method=ParkingModel.encode))
    plan = make_plan_fn(cfg)
    return {"batch": 1, "encoder": timed(encode, variables, images, k, e, target, repeats=repeats),
            "plan": timed(plan, variables, images, k, e, target, repeats=repeats)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/parkinge2e.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--only", default="plan,decode,splat", help="comma-separated subset of plan,decode,splat")
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)
    which = set(args.only.split(","))
    res = {"config": args.config, "overrides": args.set, "backbone": cfg.model.backbone, "dtype": cfg.model.dtype,
           "device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
           "cpu_count": os.cpu_count(), "machine": platform.machine(),
           "load_average_before": os.getloadavg() if hasattr(os, "getloadavg") else None}
    if "splat" in which:
        res["splat"] = bench_splat(args.repeats)
    if which & {"plan", "decode"}:
        t0 = time.perf_counter()
        variables = init_variables(cfg, jax.random.key(0))
        jax.block_until_ready(variables)
        res["init_s"] = time.perf_counter() - t0
        if "decode" in which and cfg.model.decoder_method == "transformer":
            res["decode_60"] = bench_decode(cfg, variables, args.repeats)
        if "plan" in which:
            res["plan"] = bench_plan(cfg, variables, args.repeats)
    res["load_average_after"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    sys.exit(main())
