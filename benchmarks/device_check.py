"""The GPU check in one command: training throughput at full size, planning latency
and the tests, each stage in its own process under a time budget, results as JSON.

    python -m benchmarks.device_check --out DIR [--budget-s 520] [--only train,plan]
    python -m benchmarks.device_check --out DIR --quick      # tiny sizes: checks the script itself

Stages, in order (a stage gets what is left of the budget, at most its own share):
- `env`: jax version, backend and devices;
- `train`: `bench_train.py` on configs/parkinge2e.yaml at batch 16 (the GPU goal: ≥ 200 samples/s),
  float32 against `model.dtype=bfloat16`, steps alternating in one process;
- `plan`: `bench_model.py --only plan,decode` on the same config (plan latency at batch 1);
- `tests`: `pytest -x -m "not slow"` over tests/models and tests/train, the part that runs on the
  default backend, with JAX's GPU memory preallocation off (the tests start training processes).
`DIR/device_check.json` is rewritten after every stage, so a run stopped at its limit keeps what
finished; each stage's output is in `DIR/<stage>.log`. This process never imports jax: on a GPU
the stage that runs owns the device's memory.

On a GPU machine without PyPI access, `benchmarks/device_wheels.sh` fetches elsewhere the
dependencies a stock JAX image lacks (benchmarks/README.md, "On a GPU machine").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("env", "train", "plan", "tests")
# writes its JSON to argv[1], as the benchmarks write theirs to --out
ENV_PROBE = ("import json, sys, jax, flax, optax; d = jax.devices(); open(sys.argv[1], 'w').write(json.dumps("
             "{'jax': jax.__version__, 'flax': flax.__version__, 'optax': optax.__version__, "
             "'backend': jax.default_backend(), 'devices': [str(x) for x in d], 'device_kind': d[0].device_kind}))")


def stages(quick: bool, out: Path) -> list[tuple[str, list[str], float]]:
    """(name, argv, share of the budget) in run order."""
    config = "configs/tiny.yaml" if quick else "configs/parkinge2e.yaml"
    batch, steps, repeats = ("2", "1", "1") if quick else ("16", "5", "5")
    tests = ["tests/test_config.py"] if quick else ["tests/models", "tests/train"]
    py = sys.executable
    return [
        ("env", [py, "-c", ENV_PROBE, str(out / "env.json")], 0.1),
        # bfloat16 on CPU (quick) is emulated and compiles for minutes: float32 alone there
        ("train", [py, "-m", "benchmarks.bench_train", "--config", config, "--batch", batch, "--steps", steps,
                   *([] if quick else ["--against", "model.dtype=bfloat16"]), "--out", str(out / "train.json")], 0.5),
        ("plan", [py, "-m", "benchmarks.bench_model", "--config", config, "--only", "plan,decode",
                  "--repeats", repeats, "--out", str(out / "plan.json")], 0.25),
        ("tests", [py, "-m", "pytest", "-q", "-x", "-m", "not slow", "-p", "no:cacheprovider", *tests], 1.0),
    ]


def run_stage(name: str, argv: list[str], timeout: float, out: Path) -> dict:
    log = out / f"{name}.log"
    t0 = time.monotonic()
    with log.open("w") as f:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if name == "tests":  # the test process and the training runs it starts share the GPU
            env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
        proc = subprocess.Popen(argv, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            rc, timed_out = proc.wait(timeout=timeout), False
        except subprocess.TimeoutExpired:
            proc.kill()
            rc, timed_out = proc.wait(), True
    text = log.read_text(errors="replace")
    rec = {"argv": argv[1:], "rc": rc, "timed_out": timed_out, "seconds": round(time.monotonic() - t0, 1),
           "log_tail": text[-2000:]}
    result = out / f"{name}.json"
    if result.exists():
        rec["result"] = json.loads(result.read_text())
    return rec


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for device_check.json and the stage logs")
    ap.add_argument("--budget-s", type=float, default=520.0, help="wall-clock budget of the whole run")
    ap.add_argument("--quick", action="store_true", help="tiny config and one test file")
    ap.add_argument("--only", default=None, help="comma-separated subset of " + ",".join(STAGES))
    args = ap.parse_args(argv)
    if args.budget_s <= 0:
        ap.error(f"--budget-s {args.budget_s}: expected a positive number of seconds")
    only = STAGES if args.only is None else tuple(s.strip() for s in args.only.split(","))
    unknown = [s for s in only if s not in STAGES]
    if unknown:
        ap.error(f"--only {args.only}: unknown stage(s) {', '.join(unknown)}; expected some of {', '.join(STAGES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + args.budget_s
    report = {"budget_s": args.budget_s, "quick": args.quick, "date": time.strftime("%Y-%m-%d %H:%M"),
              "stages": {}}
    for name, stage_argv, share in stages(args.quick, out):
        if name not in only:
            continue
        left = deadline - time.monotonic()
        if left < 1:
            report["stages"][name] = {"skipped": "budget spent"}
        else:
            rec = run_stage(name, stage_argv, min(left, share * args.budget_s), out)
            report["stages"][name] = rec
            print(f"{name}: rc {rec['rc']}{' (timed out)' if rec['timed_out'] else ''}, {rec['seconds']} s",
                  flush=True)
        (out / "device_check.json").write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
