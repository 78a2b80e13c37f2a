"""The main job end to end in a real subprocess, on the tiny config: synthetic data -> train ->
one closed-loop learning round -> closed-loop evaluation, the report and pictures written; a
second run continues (nothing is regenerated, rolled out, relabelled, retrained or re-evaluated);
a third with other closed-loop settings evaluates again with them, and trains nothing; a fourth
with dagger.interpolate stands the round's interpolation with its start in for the round.
--no-progress keeps progress bars out of the first run's output."""

import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from jparking.train.checkpoint import resolve_checkpoint

REPO = Path(__file__).resolve().parents[1]
SETS = ["data.num_workers=0", "train.val_greedy_samples=4", "train.log_every_steps=1",
        "train.schedule=constant", "train.learning_rate=3e-3", "train.epochs=1",
        "sim.train_tasks=3", "sim.val_tasks=1", "sim.render_size=[192,108]", "eval.workers=1",
        "dagger.rounds=1", "dagger.rollout_episodes=2", "dagger.states_per_episode=2", "dagger.epochs_per_round=1",
        "dagger.eval_episodes=2", "dagger.lr_scale=1.0"]
# (dagger.lr_scale 1: the round fine-tunes at round 0's learning rate, a constant of the compiled
# train step, so that both load one program from the persistent compilation cache)


def _quickstart(workdir, *extra, flags=()):
    cmd = [sys.executable, "-m", "jparking.quickstart", "--config", str(REPO / "configs" / "tiny.yaml"),
           "--workdir", str(workdir), "--episodes", "2", *flags]
    for s in [*SETS, *extra]:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


# a tqdm bar: "  5/66 [00:20<00:23, ..."
BAR = re.compile(r"\d+/\d+ \[\d+:\d+")


@pytest.mark.slow
def test_quickstart_runs_end_to_end_and_resumes(tmp_path):
    wd = tmp_path / "qs"
    r = _quickstart(wd, flags=("--no-progress",))
    out = r.stdout
    assert not BAR.search(r.stderr), r.stderr[-3000:]  # generation, training, roll-outs, evaluation
    report = json.loads((wd / "eval" / "report.json").read_text())
    assert report["overall"]["episodes"] == 2 and len(report["episodes"]) == 2
    assert report["meta"]["blind_check"] == "other-lot" and len(report["blind"]["episodes"]) == 2
    assert {e["outcome"] for e in report["episodes"]} <= {"success", "violation", "no_slot", "collision", "timeout"}
    assert "Table I" in out and "PSR" in out and "wall time" in out
    pictures = [line.strip() for line in out.splitlines() if line.strip().endswith((".png", ".gif"))]
    assert pictures and all(Path(p).is_file() and Path(p).stat().st_size > 0 for p in pictures)
    assert (wd / "data" / "GENERATED.json").is_file()
    # the round's labelled states are tasks of the dataset, and the per-round figures are kept
    labels = json.loads((wd / "round_01" / "labels.json").read_text())
    assert labels["tasks"] and all(Path(t).parent.parent == wd / "data" / "train" for t in labels["tasks"])
    rounds = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["train_samples"] > rounds[0]["train_samples"]
    assert str(wd / "dagger.png") in pictures
    # the held-out evaluation is of the round that parked most often on the validation worlds
    best = max(rounds, key=lambda r: (r["psr"], r["round"]))["round"]
    assert Path(report["meta"]["checkpoint"]).parent.parent.parent.name == f"round_{best:02d}"

    def trained_steps():
        return [[json.loads(line)["step"] for line in (wd / r / "metrics.jsonl").read_text().splitlines()]
                for r in ("round_00", "round_01")]

    steps = trained_steps()
    stamps = [(wd / f).stat().st_mtime_ns for f in ("eval/report.json", "round_01/rollouts.json", "round_01/labels.json")]

    out2 = _quickstart(wd).stdout
    assert "[3/3 evaluate] up to date" in out2
    assert [(wd / f).stat().st_mtime_ns for f in ("eval/report.json", "round_01/rollouts.json",
                                                 "round_01/labels.json")] == stamps
    assert trained_steps() == steps  # no training step was run again

    # other closed-loop settings: both rounds and the held-out episodes are evaluated again with
    # them (not with the settings saved beside the checkpoints), and nothing is trained again
    r3 = _quickstart(wd, "eval.seed=2000000", "eval.trajectory_pub_frequency=2")
    out3 = r3.stdout
    assert "[3/3 evaluate] closed loop" in out3
    assert BAR.search(r3.stderr)  # without --no-progress its evaluations show their bars
    report = json.loads((wd / "eval" / "report.json").read_text())
    assert report["meta"]["seed"] == 2000000
    assert report["meta"]["quickstart"]["eval"]["trajectory_pub_frequency"] == 2
    for r in ("round_00", "round_01"):
        meta = json.loads((wd / r / "eval" / "report.json").read_text())["meta"]
        assert meta["eval"]["trajectory_pub_frequency"] == 2 and meta["seed"] != 2000000
    assert (wd / "round_01" / "rollouts.json").stat().st_mtime_ns == stamps[1]
    assert trained_steps() == steps

    # the round interpolated with its start: written once, evaluated in the round's place, and
    # the held-out evaluation of the chosen round's checkpoint; nothing trained or rolled out again
    out4 = _quickstart(wd, "eval.seed=2000000", "eval.trajectory_pub_frequency=2", "dagger.interpolate=0.25").stdout
    mixed_dir = wd / "round_01" / "interpolated_0.25"
    ckptr = ocp.StandardCheckpointer()
    start = ckptr.restore(resolve_checkpoint(wd / "round_00", "best") / "variables")
    tuned = ckptr.restore(resolve_checkpoint(wd / "round_01", "best") / "variables")
    mixed = ckptr.restore(mixed_dir / "variables")
    ckptr.close()
    moved = 0.0
    for a, b, m in zip(*(jax.tree.leaves(t) for t in (start, tuned, mixed)), strict=True):
        a, b, m = (np.asarray(x, np.float64) for x in (a, b, m))
        np.testing.assert_allclose(m, 0.75 * a + 0.25 * b, rtol=1e-6, atol=1e-7)
        moved = max(moved, float(np.abs(b - a).max()))
    assert moved > 1e-4  # the round changed its start, so the check above can tell
    meta = json.loads((wd / "round_01" / "eval" / "report.json").read_text())["meta"]
    assert meta["checkpoint"] == str(mixed_dir)
    rounds = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
    best = max(rounds, key=lambda r: (r["psr"], r["round"]))["round"]
    held_out = json.loads((wd / "eval" / "report.json").read_text())["meta"]["checkpoint"]
    assert held_out == (str(mixed_dir) if best == 1 else str(resolve_checkpoint(wd / "round_00", "best"))), out4[-2000:]
    assert (wd / "round_01" / "rollouts.json").stat().st_mtime_ns == stamps[1]
    assert trained_steps() == steps
