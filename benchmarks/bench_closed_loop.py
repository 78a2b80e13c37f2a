"""Closed-loop throughput: episodes per minute with the expert and with the tiny model.

    python -m benchmarks.bench_closed_loop [--episodes 12] [--workers 1 2] [--planners expert model]
                                           [--config configs/tiny.yaml] [--out results.json]

The model is the tiny config's network with random weights (its plans do not park, so its
episodes mostly run to the time-out: set --timeout to what a real evaluation uses, 60 s by
default in the config). Each (planner, workers) pair runs the same held-out episodes without
the GIF; the time includes building the planner (the model's compilation) and every worker's
start-up, as a user of evaluate.py sees it.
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/tiny.yaml")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--planners", nargs="+", default=["expert", "model"], choices=("expert", "model"))
    p.add_argument("--timeout", type=float, help="episode time-out (s); default: the config's")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args(argv)

    import jax

    from jparking.eval import run_evaluation

    cfg = load_config(args.config)
    if args.timeout:
        cfg = cfg.replace(eval=dataclasses.replace(cfg.eval, timeout_s=args.timeout))
    rows = []
    for kind in args.planners:
        variables = None
        if kind == "model":
            from jparking.models import init_variables
            variables = init_variables(cfg, jax.random.key(0))
        for workers in args.workers:
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                rep = run_evaluation(cfg, kind, variables, out, args.episodes, workers=workers,
                                     gif_episodes=0, progress=False)
                wall = time.perf_counter() - t0
            o = rep["overall"]
            row = {"planner": kind, "workers": workers, "episodes": args.episodes, "wall_s": round(wall, 2),
                   "episodes_per_min": round(60 * args.episodes / wall, 2),
                   "sim_s_per_episode": None, "psr": o["psr"], "timeout_rate": o["timeout_rate"]}
            times = [e["time_s"] for e in rep["episodes"]]
            row["sim_s_per_episode"] = round(sum(times) / len(times), 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"config": args.config, "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()  # before jax starts its threads: no per-step page faults
    sys.exit(main())
