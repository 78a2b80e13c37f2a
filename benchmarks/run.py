"""Run every benchmark on the current backend; write JSON and a markdown table.

    python benchmarks/run.py --out results.json [--quick]

Each benchmark runs in its own subprocess (a fresh JAX runtime, its own compile) and writes its
JSON; this script gathers them with the machine, backend, jax version and configs into `--out`
and prints a markdown table (also written next to it as .md). `--quick` shrinks every case so
the whole run fits in about 5 minutes on 2 CPU cores; the full run times the B4 network too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def cases(quick: bool) -> dict[str, list[str]]:
    if quick:
        return {
            "pipeline": ["bench_pipeline.py", "--tasks", "2", "--frames", "40", "--batch", "8", "--batches", "30"],
            "renderer": ["bench_renderer.py", "--frames", "30", "--processes", "1"],
            "model_tiny": ["bench_model.py", "--config", "configs/tiny.yaml", "--repeats", "3"],
            "train_tiny": ["bench_train.py", "--config", "configs/tiny.yaml", "--batch", "16", "--steps", "3"],
            "closed_loop": ["bench_closed_loop.py", "--episodes", "4", "--workers", "1", "--planners", "expert"],
        }
    return {
        "pipeline": ["bench_pipeline.py"],
        "renderer": ["bench_renderer.py", "--generate", "4"],
        "model_b4": ["bench_model.py", "--config", "configs/parkinge2e.yaml"],
        "train_tiny": ["bench_train.py", "--config", "configs/tiny.yaml", "--batch", "16"],
        "train_quickstart": ["bench_train.py", "--config", "configs/quickstart.yaml", "--batch", "16"],
        "train_b4": ["bench_train.py", "--config", "configs/parkinge2e.yaml", "--batch", "1", "--steps", "3"],
        "closed_loop": ["bench_closed_loop.py", "--episodes", "12", "--workers", "1", "2",
                        "--config", "configs/quickstart.yaml"],
    }


def run_case(name: str, argv: list[str], out_dir: Path, timeout: float) -> dict:
    out = out_dir / f"{name}.json"
    cmd = [sys.executable, str(HERE / argv[0]), *argv[1:], "--out", str(out)]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "command": " ".join(argv)}
    wall = time.perf_counter() - t0
    if r.returncode != 0 or not out.is_file():
        return {"error": (r.stderr or r.stdout)[-800:], "command": " ".join(argv)}
    res = json.loads(out.read_text())
    return {"command": " ".join(argv), "wall_s": round(wall, 1), "result": res}


def flatten(prefix: str, value, rows: list) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(f"{prefix}.{k}" if prefix else k, v, rows)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            flatten(f"{prefix}[{i}]", v, rows)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        rows.append((prefix, value))


def markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"Benchmarks {report['date']} on {m['cpu']} ({m['cores']} cores), backend {m['backend']} "
             f"({m['device']}), jax {m['jax']}{' — quick' if report['quick'] else ''}", "",
             "| benchmark | figure | value |", "|---|---|---|"]
    for name, case in report["benchmarks"].items():
        if "error" in case:
            lines.append(f"| {name} | error | {case['error'].splitlines()[-1][:120] if case['error'] else '?'} |")
            continue
        rows: list = []
        flatten("", case["result"], rows)
        for key, val in rows:
            lines.append(f"| {name} | {key} | {val:g} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated benchmark names")
    ap.add_argument("--timeout", type=float, default=1800, help="per benchmark (s)")
    args = ap.parse_args(argv)
    import jax

    chosen = cases(args.quick)
    if args.only:
        chosen = {k: v for k, v in chosen.items() if k in args.only.split(",")}
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    report = {"date": time.strftime("%Y-%m-%d"), "quick": args.quick,
              "machine": {"cpu": cpu, "cores": os.cpu_count(), "backend": jax.default_backend(),
                          "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
                          "python": platform.python_version()},
              "benchmarks": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv_ in chosen.items():
            print(f"running {name}: {' '.join(argv_)}", flush=True)
            report["benchmarks"][name] = run_case(name, argv_, Path(tmp), args.timeout)
    Path(args.out).write_text(json.dumps(report, indent=1))
    md = markdown(report)
    Path(args.out).with_suffix(".md").write_text(md)
    print(md)
    return 0 if not any("error" in c for c in report["benchmarks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
