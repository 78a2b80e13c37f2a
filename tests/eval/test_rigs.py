"""Evaluation on another car's rig: what is rendered, what the report says, and clear errors."""

import dataclasses
import json

import numpy as np

from jparking.config import load_config
from jparking.eval import cli as evaluate
from jparking.eval.closed_loop import EpisodeSpec, run_episodes
from jparking.geometry import load_camera_config
from jparking.sim.renderer import Renderer
from jparking.sim.scene import generate_scene
from tests.eval.test_ablation import LookingStraightLine

CARLA_RIG = "configs/rigs/carla_400x300_fov100.json"
CFG = load_config("configs/tiny.yaml", ["sim.render_size=[96,54]"])
SEED = CFG.eval.seed + 5


def test_an_episode_on_another_rig_renders_that_rig_at_its_own_aspect():
    cfg = CFG.replace(sim=dataclasses.replace(CFG.sim, camera_config=CARLA_RIG))
    scene = generate_scene(SEED, "A", cfg.sim)
    start = (float(scene.target.center[0]) + 5.0, 0.0, 0.0)
    planner = LookingStraightLine()
    run_episodes([EpisodeSpec(0, "A", 0, scene_seed=SEED, start=start)], planner, cfg)
    first = planner.seen[0].images
    assert first.shape == (4, 72, 96, 3)  # 400x300 is 4:3: 96 wide, 72 high
    expected = Renderer(scene, load_camera_config(CARLA_RIG), render_size=(96, 72)).render(np.array(start))
    np.testing.assert_array_equal(first, expected)
    nominal = Renderer(scene, load_camera_config(""), render_size=(96, 54)).render(np.array(start))
    assert nominal.shape != first.shape


def test_the_report_names_the_rig_and_the_calibration(tmp_path):
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--episodes", "1",
                        "--camera-config", CARLA_RIG, "--gif-episodes", "0", "--no-progress",
                        "--out", str(tmp_path)])
    assert rc == 0
    meta = json.loads((tmp_path / "report.json").read_text())["meta"]
    assert meta["rig"] == CARLA_RIG and meta["calibration"] is None  # the expert is told nothing
    assert f"- rig: {CARLA_RIG}" in (tmp_path / "report.md").read_text()


def test_bad_rig_flags_are_clear_errors(tmp_path, capsys):
    bad = load_camera_config(CARLA_RIG)
    bad["CAM_LEFT"]["intrinsics"]["fov"] = 200
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--camera-config", str(path),
                        "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "argument --camera-config" in err and "CAM_LEFT.intrinsics.fov = 200" in err
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--calibration", CARLA_RIG,
                        "--out", str(tmp_path / "o")])
    assert rc == 2 and "--calibration" in capsys.readouterr().err
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--camera-config",
                        str(tmp_path / "none.json"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "none.json: camera config not found" in capsys.readouterr().err


def test_split_val_evaluates_validation_worlds_and_says_so(tmp_path):
    from jparking.sim.generate import SPLITS

    seeds = {}
    for split in ("test", "val"):
        out = tmp_path / split
        rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--episodes", "2",
                            "--split", split, "--gif-episodes", "0", "--no-progress", "--out", str(out)])
        assert rc == 0
        report = json.loads((out / "report.json").read_text())
        assert report["meta"]["split"] == split and f"- split: {split}" in (out / "report.md").read_text()
        seeds[split] = [e["scene_seed"] for e in report["episodes"]]
        assert all(s % 4 == SPLITS[split] for s in seeds[split])  # the split's own seed space
    assert not set(seeds["test"]) & set(seeds["val"])
