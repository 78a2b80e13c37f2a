"""What this machine can do at best under XLA: float32 matmul rate and memory bandwidth.

    python -m benchmarks.bench_roofline [--out FILE]

The ceilings the speed goals are judged against (benchmarks/README.md): a network of F FLOPs
cannot run in less than F / matmul rate, and a decode step that streams W bytes of weights
cannot run in less than W / bandwidth. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.bench_model import timed


def median_s(fn, *args, repeats: int) -> float:
    """Median seconds of `fn(*args)` after a warm-up call (bench_model.timed)."""
    return timed(fn, *args, repeats=repeats)["median_ms"] / 1e3


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    res = {"backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind)}

    key = jax.random.key(0)
    for m, k, n in ((4096, 1024, 1024), (65536, 576, 64)):  # a large square-ish GEMM; a conv-shaped one
        a = jax.random.normal(key, (m, k), jnp.float32)
        b = jax.random.normal(key, (k, n), jnp.float32)
        t = median_s(jax.jit(jnp.matmul), a, b, repeats=args.repeats)
        res[f"matmul_{m}x{k}x{n}_gflop_per_s"] = round(2 * m * k * n / t / 1e9, 1)

    x = jnp.ones((64 << 20,), jnp.float32)  # 256 MB, far beyond any cache
    t = median_s(jax.jit(lambda v: v * 1.5 + 1.0), x, repeats=args.repeats)
    res["stream_read_write_gb_per_s"] = round(2 * x.nbytes / t / 1e9, 1)  # one read + one write
    w = jax.random.normal(key, (6_000_000 // 2048, 2048), jnp.float32)  # 24 MB: the B4 decoder's weights
    v = jnp.ones((2048,), jnp.float32)
    t = median_s(jax.jit(jnp.matmul), w, v, repeats=args.repeats)
    res["matvec_24MB_ms"] = round(t * 1e3, 2)
    res["matvec_24MB_gb_per_s"] = round(w.nbytes / t / 1e9, 1)
    # the same product with bfloat16 weights (half the bytes), accumulated in float32
    wb = w.astype(jnp.bfloat16)
    t = median_s(jax.jit(lambda w, v: jnp.dot(w, v.astype(jnp.bfloat16), preferred_element_type=jnp.float32)),
                 wb, v, repeats=args.repeats)
    res["matvec_24MB_as_bfloat16_ms"] = round(t * 1e3, 2)

    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    main()
