"""Run every benchmark on the current backend; write JSON and a markdown table.

    python -m benchmarks.run --out results.json [--quick]

Each benchmark runs in its own subprocess (a fresh JAX runtime, its own compile) and writes its
JSON; this script gathers them with the machine, backend, jax version and configs into `--out`
and prints a markdown table (also written next to it as .md). `--quick` shrinks every case so
the whole run fits in about 5 minutes on 2 CPU cores; the full run times the B4 network too, and
the PyTorch reference network on the same machine (`bench_torch_reference.py`, when the torch
extra is installed), the baseline of the B4 speed goals.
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

REPO = Path(__file__).resolve().parents[1]


def cases(quick: bool) -> dict[str, list[str]]:
    if quick:
        return {
            "roofline": ["bench_roofline"],
            "pipeline": ["bench_pipeline", "--tasks", "2", "--frames", "40", "--batch", "8", "--batches", "30"],
            "renderer": ["bench_renderer", "--frames", "30", "--processes", "1"],
            "model_tiny": ["bench_model", "--config", "configs/tiny.yaml", "--repeats", "3"],
            "train_tiny": ["bench_train", "--config", "configs/tiny.yaml", "--batch", "16", "--steps", "3"],
            "closed_loop": ["bench_closed_loop", "--episodes", "4", "--workers", "1", "--planners", "expert"],
        }
    return {
        "roofline": ["bench_roofline"],
        "pipeline": ["bench_pipeline"],
        "renderer": ["bench_renderer", "--generate", "4"],
        "model_b4": ["bench_model", "--config", "configs/parkinge2e.yaml"],
        "train_tiny": ["bench_train", "--config", "configs/tiny.yaml", "--batch", "16"],
        "train_quickstart": ["bench_train", "--config", "configs/quickstart.yaml", "--batch", "16"],
        "train_b4": ["bench_train", "--config", "configs/parkinge2e.yaml", "--batch", "1", "--steps", "3"],
        "closed_loop": ["bench_closed_loop", "--episodes", "12", "--workers", "1", "2",
                        "--config", "configs/quickstart.yaml"],
        # the baseline of the B4 goals, on this machine (needs the torch extra)
        "torch_reference": ["bench_torch_reference", "--steps", "3", "--repeats", "3"],
    }


def has_torch_extra() -> bool:
    import importlib.util
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "efficientnet_pytorch"))


def run_case(name: str, argv: list[str], out_dir: Path, timeout: float) -> dict:
    out = out_dir / f"{name}.json"
    cmd = [sys.executable, "-m", f"benchmarks.{argv[0]}", *argv[1:], "--out", str(out)]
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


# The headline figures of each benchmark: (case-name prefix, flattened key ({i}: each run of a
# list), label (a function of the flattened figures and i), unit, the reference's figure or the
# goal on a 2-core CPU (the project's goals); "B4 ..." ones apply to B4 cases only).
HEADLINES = [
    ("roofline", "matmul_4096x1024x1024_gflop_per_s", lambda f, i: "float32 matmul 4096×1024×1024 (the ceiling)",
     "GFLOP/s", ""),
    ("roofline", "matvec_24MB_gb_per_s", lambda f, i: "matrix-vector, 24 MB of weights (the decoder's)",
     "GB/s", ""),
    ("pipeline", "pipeline_samples_per_s_0_workers", lambda f, i: "input pipeline, 0 worker processes",
     "samples/s", ""),
    ("pipeline", "pipeline_samples_per_s_2_workers", lambda f, i: "input pipeline, 2 worker processes",
     "samples/s", "goal 150"),
    ("renderer", "runs[{i}].frames_per_s",
     lambda f, i: f"renderer, 4 cameras, {f[f'runs[{i}].processes']:g} process(es)", "frames/s", "goal 50"),
    ("model", "splat.scatter_add_forward.median_ms", lambda f, i: "splat (scatter-add), forward", "ms", ""),
    ("model", "splat.scatter_add_forward_backward.median_ms",
     lambda f, i: "splat (scatter-add), gradient of a weighted sum (a gather; XLA drops the forward)", "ms", ""),
    ("model", "splat.sort_cumsum_forward.median_ms", lambda f, i: "sort + cumsum pooling, forward", "ms", ""),
    ("model", "decode_60.cached.median_ms", lambda f, i: "decode 60 tokens, KV cache, batch 1", "ms",
     "B4 goal 30"),
    ("model", "decode_60.uncached.median_ms", lambda f, i: "decode 60 tokens, uncached, batch 1", "ms",
     "B4 reference ≈ 520 (AVX-512)"),
    ("model", "plan.encoder.median_ms", lambda f, i: "encoder (images + target → fused BEV), batch 1", "ms",
     "B4 reference ≈ 410 (AVX-512)"),
    ("model", "plan.plan.median_ms", lambda f, i: "plan (encoder, decode, smoothing), batch 1", "ms",
     "B4 goal 250, reference ≈ 1000 (AVX-512)"),
    ("train", "samples_per_s", lambda f, i: f"training step, batch {f['batch']:g}", "samples/s",
     "B4 batch 1: goal ≥ 2× torch_reference"),
    ("train", "step_s", lambda f, i: f"training step time, batch {f['batch']:g}", "s",
     "B4 batch 1: reference ≈ 1.9 (AVX-512)"),
    ("train", "compile_s", lambda f, i: "training step compile", "s", ""),
    ("closed_loop", "results[{i}].episodes_per_min",
     lambda f, i: f"closed loop, {f[f'results[{i}].workers']:g} worker(s)", "episodes/min", ""),
    ("closed_loop", "results[{i}].psr", lambda f, i: "closed loop PSR (expert planner: 100 expected)", "%", ""),
    ("torch_reference", "train_samples_per_s",
     lambda f, i: f"PyTorch reference, training step, batch {f['batch']:g}", "samples/s", "this machine"),
    ("torch_reference", "train_step_s",
     lambda f, i: f"PyTorch reference, training step time, batch {f['batch']:g}", "s", "this machine"),
    ("torch_reference", "encode_ms", lambda f, i: "PyTorch reference, encoder, batch 1", "ms", "this machine"),
    ("torch_reference", "decode_60_uncached_ms",
     lambda f, i: "PyTorch reference, 60 uncached decoder steps, batch 1", "ms", "this machine"),
    ("torch_reference", "plan_ms", lambda f, i: "PyTorch reference, plan, batch 1", "ms", "this machine"),
]


def headline_rows(name: str, flat: dict) -> list[tuple[str, float, str, str]]:
    """(label, value, unit, reference) of the headline figures found in a case's results."""
    rows = []
    for prefix, key, label, unit, ref in HEADLINES:
        if not name.startswith(prefix):
            continue
        for i in range(64) if "{i}" in key else [0]:
            k = key.replace("{i}", str(i))
            if k not in flat:
                break
            shown = ref if (name.endswith("b4") or not ref.startswith("B4")) else ""
            rows.append((label(flat, i), flat[k], unit, shown))
    return rows


def markdown(report: dict) -> str:
    """A headline table (one row per figure that matters, with the reference or goal) followed
    by every number each benchmark returned."""
    m = report["machine"]
    head = [f"Benchmarks {report['date']} on {m['cpu']} ({m['cores']} cores), backend {m['backend']} "
            f"({m['device']}), jax {m['jax']}{' — quick' if report['quick'] else ''}", "",
            "| benchmark | figure | value | unit | reference / goal |", "|---|---|---:|---|---|"]
    every = ["", "All figures:", "", "| benchmark | figure | value |", "|---|---|---|"]
    commands = ["", "Commands (configs under configs/, run from the repository root):", ""]
    for name, case in report["benchmarks"].items():
        commands.append(f"- {name}: `python -m benchmarks.{case.get('command', '?')}`"
                        + (f" ({case['wall_s']:g} s)" if "wall_s" in case else ""))
        if "error" in case:
            err = case["error"].splitlines()[-1][:120] if case["error"] else "?"
            head.append(f"| {name} | error | {err} | | |")
            continue
        rows: list = []
        flatten("", case["result"], rows)
        for label, val, unit, ref in headline_rows(name, dict(rows)):
            head.append(f"| {name} | {label} | {val:.4g} | {unit} | {ref} |")
        every.extend(f"| {name} | {key} | {val:g} |" for key, val in rows)
    return "\n".join(head + commands + every) + "\n"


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
    if "torch_reference" in chosen and not has_torch_extra():
        print("skipping torch_reference: needs the torch extra (pip install torch==2.13.0 "
              "efficientnet_pytorch==0.7.1)", flush=True)
        del chosen["torch_reference"]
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
