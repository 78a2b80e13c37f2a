"""evaluate.py end to end on the tiny config: report files, and clear errors for bad runs."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from jparking.config import load_config
from jparking.eval import cli as evaluate
from jparking.eval.closed_loop import EpisodeSpec, make_episodes, run_episodes
from jparking.eval.planners import ExpertPlanner, StraightLinePlanner
from jparking.eval.report import build_report, current_report, markdown, write_report
from jparking.sim.scene import generate_scene
from tests._datasets import write_small_dataset

TINY = "configs/tiny.yaml"
RATES = ("psr", "nsr", "pvr", "collision_rate", "timeout_rate")
KEYS = {*RATES, "ape_m", "aoe_deg", "apt_s", "aps", "episodes", *(f"{r}_ci" for r in RATES)}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory as train.py leaves it: config.yaml and one (random-init) checkpoint."""
    from jparking.models import init_variables
    from jparking.train.checkpoint import RunCheckpoints

    wd = tmp_path_factory.mktemp("run")
    cfg = load_config(TINY)
    (wd / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    ck = RunCheckpoints(wd)
    ck.save_latest(1, init_variables(cfg, jax.random.key(0)), {"step": np.int32(1)}, {"epoch": 0, "step": 1})
    ck.wait()
    ck.close()
    write_small_dataset(wd / "data")  # the run's own dataset: <workdir>/data (data.data_dir "")
    return wd


def _check_report(out: Path, episodes: int):
    rep = json.loads((out / "report.json").read_text())  # strict JSON: NaN written as null
    assert KEYS <= set(rep["overall"]) and rep["overall"]["episodes"] == episodes
    for group in [rep["overall"], *rep["scenes"].values()]:
        assert KEYS <= set(group)
        for r in RATES:  # every rate inside its interval, in percent
            lo, hi = group[f"{r}_ci"]
            assert 0.0 <= lo <= group[r] <= hi <= 100.0 and lo < hi
    assert len(rep["episodes"]) == episodes
    md = (out / "report.md").read_text()
    assert "Table I" in md and "| **Avg** |" in md and "95% Wilson interval" in md
    assert list(out.glob("bev_*.png"))
    return rep


def test_report_files_from_hand_run_episodes(tmp_path):
    cfg = load_config(TINY)
    scene = generate_scene(cfg.eval.seed, "A", cfg.sim)
    specs = [EpisodeSpec(0, "A", 0, scene_seed=cfg.eval.seed, start=(scene.target.center[0] + 5.0, 0.0, 0.0))]
    results = run_episodes(specs, StraightLinePlanner(length=2.0), cfg, record_frames=lambda s: True)
    rep = build_report(results, cfg, {"planner": "straight"})
    files = write_report(rep, results, cfg, tmp_path)
    _check_report(tmp_path, 1)
    assert (tmp_path / "bev_no_slot.png").is_file() and files["gif"].stat().st_size > 0
    assert rep["overall"]["ape_m"] is None and rep["overall"]["nsr"] == 100.0
    assert "no_slot" in json.dumps(rep["episodes"])
    assert markdown(rep).count("\n| ") >= 3


def test_a_stamped_report_is_current_only_for_its_own_stamp(tmp_path):
    cfg = load_config(TINY)
    scene = generate_scene(cfg.eval.seed, "A", cfg.sim)
    specs = [EpisodeSpec(0, "A", 0, scene_seed=cfg.eval.seed, start=(scene.target.center[0] + 5.0, 0.0, 0.0))]
    results = run_episodes(specs, StraightLinePlanner(length=2.0), cfg)
    stamp = {"checkpoint": "/w/round_01/checkpoints/best/7", "episodes": 1, "eval": {"seed": 3}}
    assert current_report(tmp_path, "quickstart", stamp) is None  # nothing written yet
    write_report(build_report(results, cfg, {"planner": "straight", "quickstart": stamp}), results, cfg, tmp_path)
    got = current_report(tmp_path, "quickstart", json.loads(json.dumps(stamp)))
    assert got is not None and got["episodes"][0]["outcome"] == "no_slot"
    assert current_report(tmp_path, "replicate", stamp) is None  # another command's stamp
    for changed in ({**stamp, "episodes": 2}, {**stamp, "eval": {"seed": 4}}, {**stamp, "checkpoint": "/w/other"}):
        assert current_report(tmp_path, "quickstart", changed) is None


def test_report_with_a_blind_run_has_its_figures_and_the_paired_difference():
    cfg = load_config(TINY)
    specs = make_episodes(cfg, 2, ("A", "B"))
    sighted = run_episodes(specs, ExpertPlanner(cfg.sim), cfg)
    # The blind run: the same episodes, blank cameras, and a planner that cannot park.
    blind = run_episodes([dataclasses.replace(s, ablation="blank") for s in specs], StraightLinePlanner(), cfg)
    assert [r.outcome.outcome for r in sighted] == ["success", "success"]
    assert all(r.outcome.outcome != "success" for r in blind)
    rep = build_report(sighted, cfg, {"planner": "expert", "blind_check": "blank"}, blind=blind)
    json.dumps(rep, allow_nan=False)
    # Wilson 2 of 2: centre = (2 + 1.920729) / 5.841459 = 0.671190, half = 0.335524 · √0.960365
    # = 0.328810 -> [34.2380, 100]; 1 of 1: (2.920729 / 4.841459 = 0.603275) − (0.404829 · 0.979982
    # = 0.396725) -> [20.6549, 100].
    assert rep["overall"]["psr_ci"] == pytest.approx([34.2380, 100.0], abs=1e-3)
    assert rep["scenes"]["A"]["psr_ci"] == pytest.approx([20.6549, 100.0], abs=1e-3)
    assert rep["blind"]["ablation"] == "blank" and rep["blind"]["overall"]["psr"] == 0.0
    assert rep["blind"]["overall"]["psr_ci"] == pytest.approx([0.0, 100 - 34.2380], abs=1e-3)
    psr = rep["sighted_minus_blind"]["overall"]["psr"]
    # Parked only sighted in both episodes: +100 points, Agresti–Min [−19.2952, 100] (test_compare.py).
    assert (psr["sighted"], psr["blind"], psr["diff"], psr["sighted_only"], psr["blind_only"]) == (100.0, 0.0, 100.0, 2, 0)
    assert psr["ci"] == pytest.approx([-19.2952, 100.0], abs=1e-3)
    assert set(rep["sighted_minus_blind"]["scenes"]) == {"A", "B"}
    md = markdown(rep)
    assert "| **Avg** | 100.0 [34.2, 100.0] | 0.0 [0.0, 65.8] |" in md
    assert "Table I, blind" in md and "blank images" in md
    assert "PSR sighted − blind: +100.0 points [-19.3, +100.0] over 2 episodes" in md
    assert "| **All** | PSR | 0.0 | 100.0 | +100.0 [-19.3, +100.0] | 0 | 2 | 2 |" in md
    with pytest.raises(ValueError, match="one camera ablation"):
        build_report(sighted, cfg, {}, blind=sighted)


@pytest.mark.slow  # initialising and compiling even the tiny network takes a minute or more on 2 cores
def test_evaluate_model_run_writes_the_report(run_dir, tmp_path):
    out = tmp_path / "eval"
    rc = evaluate.main(["--workdir", str(run_dir), "--checkpoint", "latest", "--episodes", "2", "--scenes", "A,B",
                        "--timeout", "2", "--workers", "1", "--gif-episodes", "1", "--no-progress",
                        "--open-loop", "--blind-check", "sky", "--out", str(out)])
    assert rc == 0
    rep = _check_report(out, 2)
    assert set(rep["scenes"]) == {"A", "B"} and rep["meta"]["planner"] == "model"
    assert (out / "episodes.gif").is_file()
    assert rep["open_loop"]["samples"] == 10 and set(rep["open_loop"]) == {"l2", "hausdorff", "fourier", "samples"}
    assert "Table II" in (out / "report.md").read_text()
    # The blind check: the same two episodes with the sky rig, paired with the sighted ones.
    assert rep["meta"]["blind_check"] == "sky" and rep["blind"]["ablation"] == "sky"
    assert [(e["index"], e["scene_seed"]) for e in rep["blind"]["episodes"]] == \
        [(e["index"], e["scene_seed"]) for e in rep["episodes"]]
    assert rep["sighted_minus_blind"]["episodes"] == 2
    assert "What the cameras are worth" in (out / "report.md").read_text()


def test_bad_checkpoint_path_is_a_clear_error(tmp_path, capsys):
    wd = tmp_path / "run"
    wd.mkdir()
    (wd / "config.yaml").write_text(yaml.safe_dump(load_config(TINY).to_dict()))
    rc = evaluate.main(["--workdir", str(wd), "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert rc == 2
    assert "not a checkpoint step directory" in capsys.readouterr().err
    rc = evaluate.main(["--workdir", str(wd), "--out", str(tmp_path)])  # best: none saved
    assert rc == 2
    assert "no checkpoints" in capsys.readouterr().err
    rc = evaluate.main(["--workdir", str(tmp_path / "no_run"), "--out", str(tmp_path)])
    assert rc == 2
    assert "config.yaml" in capsys.readouterr().err


@pytest.mark.slow  # needs a saved checkpoint of the tiny network
def test_config_checkpoint_mismatch_is_a_clear_error(run_dir, tmp_path, capsys):
    cfg = load_config(TINY, overrides=["model.tf_de_layers=2"])
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(cfg.to_dict()))
    rc = evaluate.main(["--workdir", str(run_dir), "--checkpoint", "latest", "--config", str(other),
                        "--out", str(tmp_path)])
    assert rc == 2
    assert "does not match" in capsys.readouterr().err


def test_model_planner_needs_a_workdir(tmp_path, capsys):
    assert evaluate.main(["--out", str(tmp_path)]) == 2
    assert "--workdir" in capsys.readouterr().err


def test_set_overrides_the_evaluation_config(tmp_path, capsys):
    out = tmp_path / "expert"
    rc = evaluate.main(["--planner", "expert", "--config", TINY, "--episodes", "1", "--scenes", "A",
                        "--set", "eval.timeout_s=7", "--gif-episodes", "0", "--no-progress", "--out", str(out)])
    assert rc == 0
    assert "- timeout_s: 7.0" in (out / "report.md").read_text()
    rc = evaluate.main(["--planner", "expert", "--config", TINY, "--set", "eval.no_such_key=1", "--out", str(out)])
    assert rc == 2
    assert "no_such_key" in capsys.readouterr().err
