"""Closed-loop throughput: episodes per minute with the expert and with the tiny model.

    python -m benchmarks.bench_closed_loop [--episodes 12] [--workers 1 2] [--planners expert model]
                                           [--config configs/tiny.yaml] [--workdir RUN]
                                           [--blind-check sky] [--texture-cache 16 0] [--repeat 2]
                                           [--out results.json]

The model is the tiny config's network with random weights (its plans do not park, so its
episodes mostly run to the time-out: set --timeout to what a real evaluation uses, 60 s by
default in the config). Each (planner, workers) pair runs the same held-out episodes without
the GIF; the time includes building the planner (the model's compilation) and every worker's
start-up, as a user of evaluate.py sees it. `--workdir` takes a trained run's best checkpoint
(and its config) instead, so that the episodes drive as a real evaluation's do.

`--blind-check MODE` (other-lot, the quickstart's; sky; blank) runs every episode a second time
with the cameras ablated, as the quickstart's evaluation does; `--texture-cache N ...` times
each number of lots whose textures a process keeps (`renderer.TEXTURE_CACHE`; 0: none, every
renderer makes its own; with --workers 1: worker processes keep the default); `--repeat R` runs
each evaluation R times in one process: the planners of a process share one compiled plan function
(`make_plan_fn`), so only the first run compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

from jparking.config import load_config
from jparking.eval.closed_loop import ABLATIONS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/tiny.yaml")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--planners", nargs="+", default=["expert", "model"], choices=("expert", "model"))
    p.add_argument("--timeout", type=float, help="episode time-out (s); default: the config's")
    p.add_argument("--workdir", help="a trained run: its best checkpoint and config (default: random weights)")
    p.add_argument("--blind-check", choices=ABLATIONS[1:], help="run every episode again, ablated")
    p.add_argument("--texture-cache", type=int, nargs="+", default=[None], metavar="N",
                   help="lots whose textures a process keeps (default: renderer.TEXTURE_CACHE)")
    p.add_argument("--repeat", type=int, default=1, help="evaluations per setting in this process")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args(argv)

    import jax

    from jparking.eval import run_evaluation
    from jparking.sim import renderer

    cfg = load_config(args.config)
    trained = None
    if args.workdir:
        from jparking.train.checkpoint import load_for_inference
        cfg, trained = load_for_inference(args.workdir, "best")
    if args.timeout:
        cfg = cfg.replace(eval=dataclasses.replace(cfg.eval, timeout_s=args.timeout))
    blind = args.blind_check
    rows = []
    for kind in args.planners:
        variables = None
        if kind == "model":
            from jparking.models import init_variables
            variables = trained if trained is not None else init_variables(cfg, jax.random.key(0))
        for cache in args.texture_cache:
            if cache is not None:
                renderer.TEXTURE_CACHE = cache
            for workers in args.workers:
                for run in range(args.repeat):
                    renderer._TEXTURES.clear()
                    with tempfile.TemporaryDirectory() as out:
                        t0 = time.perf_counter()
                        rep = run_evaluation(cfg, kind, variables, out, args.episodes, workers=workers,
                                             gif_episodes=0, progress=False, blind_check=blind if kind == "model" else None)
                        wall = time.perf_counter() - t0
                    o = rep["overall"]
                    runs = args.episodes * (2 if blind and kind == "model" else 1)
                    row = {"planner": kind, "workers": workers, "episodes": runs, "blind_check": blind,
                           "texture_cache": renderer.TEXTURE_CACHE, "run": run + 1, "wall_s": round(wall, 2),
                           "episodes_per_min": round(60 * runs / wall, 2),
                           "sim_s_per_episode": None, "psr": o["psr"], "timeout_rate": o["timeout_rate"]}
                    times = [e["time_s"] for e in rep["episodes"]]
                    row["sim_s_per_episode"] = round(sum(times) / len(times), 1)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"config": args.workdir or args.config, "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    sys.exit(main())
