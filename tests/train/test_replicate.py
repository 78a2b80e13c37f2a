"""One recipe trained several times (jparking.train.replicate) on the tiny config: two trainings
with a closed-loop round each, on one generated dataset hard-linked into both, each round's
tasks only in its own training's copy; both evaluated on the same validation worlds, sighted and
blind; the table, the pooled rates and the mean over trainings checked by hand; a second run
trains and evaluates nothing again; bad arguments named."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from jparking.train import replicate
from jparking.train.checkpoint import load_for_inference

REPO = Path(__file__).resolve().parents[2]
SETS = ["data.num_workers=0", "train.val_greedy_samples=4", "train.epochs=1", "sim.train_tasks=3",
        "sim.val_tasks=1", "sim.render_size=[96,54]", "dagger.rounds=1", "dagger.rollout_episodes=2",
        "dagger.states_per_episode=1", "dagger.epochs_per_round=1", "dagger.eval_episodes=2",
        "dagger.beta=1.0"]
# (beta 1: the round's roll-outs are the oracle's, whose states it can always label, so that
# every training's round writes tasks)
# t(0.975, 1): the 97.5% quantile of Student's t with one degree of freedom, tan(0.475·π)
T_975_1 = math.tan(0.475 * math.pi)


def _args(wd, *extra):
    args = ["--config", str(REPO / "configs" / "tiny.yaml"), "--workdir", str(wd), "--episodes", "3",
            "--split", "val", "--seed", "5", "--no-progress", *extra]
    for s in SETS:
        args += ["--set", s]
    return args


def _tasks(data: Path) -> set[str]:
    return {p.name for p in (data / "train").glob("scene_*/*") if p.is_dir()}


@pytest.mark.slow
def test_two_trainings_on_one_dataset_evaluated_pooled_and_resumed(tmp_path, capsys):
    wd = tmp_path / "recipe"
    assert replicate.main(_args(wd, "--seeds", "1", "2")) == 0
    out = capsys.readouterr().out
    rep = json.loads((wd / "replicate.json").read_text())
    assert (wd / "replicate.md").read_text().strip() in out

    # one dataset: the base files are the trainings' files (hard links); each round's tasks
    # are in its own training's copy only
    base = _tasks(wd / "data")
    assert base and not any(t.startswith("dagger_") for t in base)
    some_file = next(p for p in (wd / "data" / "train").rglob("*") if p.is_file())
    for s in (1, 2):
        data = wd / f"seed_{s}" / "data"
        copy = data / some_file.relative_to(wd / "data")
        assert os.stat(copy).st_ino == os.stat(some_file).st_ino
        labelled = json.loads((wd / f"seed_{s}" / "round_01" / "labels.json").read_text())["tasks"]
        assert labelled and all(Path(t).parent.parent == data / "train" for t in labelled)
        assert _tasks(data) - base == {Path(t).name for t in labelled} and base < _tasks(data)
    assert _tasks(wd / "data") == base

    # two trainings: each its own seed, and other weights
    weights = []
    for s in (1, 2):
        cfg, variables = load_for_inference(wd / f"seed_{s}" / "round_00", "best")
        assert cfg.train.seed == s
        weights.append(np.asarray(variables["params"]["trajectory_decoder"]["output"]["kernel"]))
    assert not np.allclose(weights[0], weights[1])

    # each training's chosen round on the same episodes, sighted and blind
    reports = [json.loads((wd / f"seed_{s}" / "eval_val" / "report.json").read_text()) for s in (1, 2)]
    keys = [[(e["index"], e["scene"], e["scene_seed"]) for e in r["episodes"]] for r in reports]
    assert keys[0] == keys[1] and len(keys[0]) == 3
    assert all(r["meta"]["split"] == "val" and r["meta"]["seed"] == 5 for r in reports)
    for s, r, row in zip((1, 2), reports, rep["trainings"]):
        assert row["train_seed"] == s and len(r["blind"]["episodes"]) == 3 and r["blind"]["ablation"] == "other-lot"
        records = [json.loads(line) for line in (wd / f"seed_{s}" / "metrics.jsonl").read_text().splitlines()]
        psrs = [rec["psr"] for rec in records]
        assert row["validation_worlds_psr"] == psrs
        assert row["round"] == max(range(len(psrs)), key=lambda k: (psrs[k], k))
        assert f"round_{row['round']:02d}" in r["meta"]["checkpoint"]
        # the rates by hand from the episode rows
        assert row["psr"] == pytest.approx(100 * sum(e["outcome"] == "success" for e in r["episodes"]) / 3)
        assert row["blind_psr"] == pytest.approx(100 * sum(e["outcome"] == "success"
                                                           for e in r["blind"]["episodes"]) / 3)

    # pooled over the six episodes, and the mean over the two trainings with its t interval
    successes = sum(e["outcome"] == "success" for r in reports for e in r["episodes"])
    assert rep["pooled"]["overall"]["episodes"] == 6
    assert rep["pooled"]["overall"]["psr"] == pytest.approx(100 * successes / 6)
    a, b = (row["psr"] for row in rep["trainings"])
    mean, sd = (a + b) / 2, abs(a - b) / math.sqrt(2)
    assert rep["psr"]["mean"] == pytest.approx(mean) and rep["psr"]["sd"] == pytest.approx(sd)
    half = T_975_1 * sd / math.sqrt(2)
    assert rep["psr"]["ci"] == pytest.approx([mean - half, mean + half])
    d = [row["psr"] - row["blind_psr"] for row in rep["trainings"]]
    assert rep["sighted_minus_blind"]["mean"] == pytest.approx(sum(d) / 2)
    assert "Across trainings" in out and "| 1 |" in out and "| 2 |" in out

    # again: nothing trained, rolled out, labelled or evaluated anew
    files = [wd / f"seed_{s}" / f for s in (1, 2) for f in ("round_00/metrics.jsonl", "round_01/metrics.jsonl",
                                                          "round_01/labels.json", "eval_val/report.json")]
    stamps = [f.stat().st_mtime_ns for f in files]
    assert replicate.main(_args(wd, "--seeds", "1", "2")) == 0
    assert [f.stat().st_mtime_ns for f in files] == stamps
    assert json.loads((wd / "replicate.json").read_text())["trainings"] == rep["trainings"]
    # against itself: the same episodes, no difference
    assert replicate.main(_args(wd, "--seeds", "1", "2", "--against", str(wd))) == 0
    assert json.loads((wd / "replicate.json").read_text())["against"]["psr"]["diff"] == pytest.approx(0.0)
    assert [f.stat().st_mtime_ns for f in files] == stamps


def test_bad_arguments_are_named(tmp_path, capsys):
    wd = tmp_path / "bad"
    assert replicate.main(_args(wd, "--seeds", "3", "3")) == 2
    assert "--seeds 3 3" in capsys.readouterr().err
    assert replicate.main(_args(wd, "--seeds", "3", "--seed", "4000000")) == 2
    assert "dagger.eval_seed" in capsys.readouterr().err
    assert replicate.main(_args(wd, "--seeds", "3", "--episodes", "0")) == 2
    assert "--episodes 0" in capsys.readouterr().err
    assert replicate.main(_args(wd, "--seeds", "3", "--against", str(tmp_path / "none"))) == 2
    assert "--against" in capsys.readouterr().err
    assert not (wd / "data").exists()  # refused before anything was generated


def test_across_trainings_by_hand():
    m = replicate.across_trainings([60.0, 70.0, 80.0])
    # mean 70, s = 10; Student's t with two degrees of freedom: t(p) = (2p − 1) / √(2p(1 − p))
    t = 0.95 / math.sqrt(2 * 0.975 * 0.025)
    assert m["mean"] == pytest.approx(70.0) and m["sd"] == pytest.approx(10.0)
    assert m["ci"] == pytest.approx([70 - t * 10 / math.sqrt(3), 70 + t * 10 / math.sqrt(3)])
    assert replicate.across_trainings([55.0]) == {"trainings": 1, "mean": 55.0, "sd": None, "ci": None}


def test_two_recipes_compared_by_hand(tmp_path):
    # two trainings each, equal spreads: Welch's degrees of freedom are (2v)² / (v² + v²) = 2
    d = replicate.difference_of_means([60.0, 70.0], [75.0, 85.0])
    t = 0.95 / math.sqrt(2 * 0.975 * 0.025)  # t(0.975, 2), as above
    se = math.sqrt(50.0 / 2 + 50.0 / 2)
    assert d["diff"] == pytest.approx(15.0) and d["df"] == pytest.approx(2.0)
    assert d["ci"] == pytest.approx([15.0 - t * se, 15.0 + t * se])
    assert replicate.difference_of_means([60.0], [75.0, 85.0])["ci"] is None  # one training: no spread

    def rep(psrs, blinds, **kw):
        return {"split": "val", "seed": 5, "episodes": 150, **kw,
                "trainings": [{"train_seed": i, "psr": p, "blind_psr": b} for i, (p, b) in enumerate(zip(psrs, blinds))]}

    out = replicate.against(rep([75.0, 85.0], [70.0, 70.0]), rep([60.0, 70.0], [50.0, 50.0]), "A")
    assert out["psr"]["diff"] == pytest.approx(15.0) and out["blind_psr"]["diff"] == pytest.approx(20.0)
    # sighted − blind: this recipe's 5, 15 against the other's 10, 20
    assert out["sighted_minus_blind"]["diff"] == pytest.approx(-5.0)
    with pytest.raises(replicate.UserError, match="seed 7"):
        replicate.against(rep([75.0], [70.0]), rep([60.0], [50.0], seed=7), "A")
    bad = tmp_path / "replicate.json"
    bad.write_text(json.dumps({"split": "val", "trainings": []}))
    with pytest.raises(replicate.UserError, match="not a replicate.json"):
        replicate.load_replicate(tmp_path)
    with pytest.raises(FileNotFoundError, match="--against"):
        replicate.load_replicate(tmp_path / "nothing")
