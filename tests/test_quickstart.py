"""The main job end to end in a real subprocess, on the tiny config: synthetic data -> train ->
closed-loop evaluation, the report and pictures written; a second run continues (nothing is
regenerated, retrained or re-evaluated)."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SETS = ["data.num_workers=0", "train.val_greedy_samples=4", "train.log_every_steps=1",
        "train.schedule=constant", "train.learning_rate=3e-3", "train.epochs=1",
        "sim.train_tasks=3", "sim.val_tasks=1", "sim.render_size=[192,108]", "eval.workers=1"]


def _quickstart(workdir):
    cmd = [sys.executable, "-m", "jparking.quickstart", "--config", str(REPO / "configs" / "tiny.yaml"),
           "--workdir", str(workdir), "--episodes", "2"]
    for s in SETS:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_quickstart_runs_end_to_end_and_resumes(tmp_path):
    wd = tmp_path / "qs"
    out = _quickstart(wd)
    report = json.loads((wd / "eval" / "report.json").read_text())
    assert report["overall"]["episodes"] == 2 and len(report["episodes"]) == 2
    assert {e["outcome"] for e in report["episodes"]} <= {"success", "violation", "no_slot", "collision", "timeout"}
    assert "Table I" in out and "PSR" in out and "wall time" in out
    pictures = [line.strip() for line in out.splitlines() if line.strip().endswith((".png", ".gif"))]
    assert pictures and all(Path(p).is_file() and Path(p).stat().st_size > 0 for p in pictures)
    assert (wd / "data" / "GENERATED.json").is_file()
    steps = [json.loads(line)["step"] for line in (wd / "metrics.jsonl").read_text().splitlines()]
    stamp = (wd / "eval" / "report.json").stat().st_mtime_ns

    out2 = _quickstart(wd)
    assert "[3/3 evaluate] up to date" in out2
    assert (wd / "eval" / "report.json").stat().st_mtime_ns == stamp
    steps2 = [json.loads(line)["step"] for line in (wd / "metrics.jsonl").read_text().splitlines()]
    assert steps2 == steps  # no training step was run again
