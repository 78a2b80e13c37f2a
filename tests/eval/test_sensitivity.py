"""jparking.eval.sensitivity: the relative change by hand, and on real rendered views through a
tiny network: what the camera path cannot see does not move it."""

import json

import jax
import numpy as np

from jparking.config import load_config
from jparking.eval import sensitivity as sens
from jparking.models import init_variables

CFG = load_config("configs/tiny.yaml", ["sim.render_size=[96,54]"])


def test_relative_change_by_hand():
    assert sens.relative_change(np.array([3.0, 4.0]), np.array([3.0, 9.0])) == 1.0  # |(0, 5)| / |(3, 4)|
    assert sens.relative_change(np.array([[1.0, 0.0]]), np.array([[1.0, 0.0]])) == 0.0
    assert sens.relative_change(np.zeros(3), np.zeros(3)) == 0.0
    assert sens.relative_change(np.zeros(3), np.ones(3)) == float("inf")


def test_rendered_views_through_a_tiny_network(tmp_path):
    """Three validation-split starts, rendered, through a tiny network written as a run (the
    command as a user runs it): the sky rig's images differ from the cameras' own; moving the
    target leaves the camera BEV and the encoded camera map exactly as they were (the camera path
    never sees the target) and moves the fused map; showing the sky or another lot moves the
    camera BEV. Every figure is finite and the plan distances are metres >= 0."""
    from jparking.interop.convert import write_run

    views = sens.render_views(CFG, 3, CFG.eval.seed, "val")
    h, w = CFG.data.image_size
    assert views["images"].shape == views["sky"].shape == (3, 4, h, w, 3) and views["target"].shape == (3, 2)
    assert np.abs(views["images"].astype(float) - views["sky"].astype(float)).mean() > 10.0
    run = write_run(tmp_path / "run", CFG, init_variables(CFG, jax.random.key(0), 1))
    out = tmp_path / "out"
    assert sens.main(["--workdir", str(run), "--checkpoint", "latest", "--episodes", "3", "--seed",
                      str(CFG.eval.seed), "--out", str(out), "--set", "sim.render_size=[96,54]"]) == 0
    result = json.loads((out / "sensitivity.json").read_text())
    assert result["views"] == 3 and result["split"] == "val" and result["seed"] == CFG.eval.seed
    res = result["perturbations"]
    assert list(res) == list(sens.PERTURBATIONS)
    moved = res["target 1 m"]
    assert moved["camera BEV"] == 0.0 and moved["encoded camera map"] == 0.0 and moved["fused map"] > 0.0
    for name in ("sky", "other lot"):
        assert res[name]["camera BEV"] > 0.0
    for row in res.values():
        assert all(np.isfinite(v) and v >= 0.0 for v in row.values())
    md = (out / "sensitivity.md").read_text()
    assert md.count("\n| ") == 5 and "| target 1 m | 0.000 | 0.000 |" in md  # header, rule, three rows


def test_cli_refuses_too_few_views_and_a_missing_run(tmp_path, capsys):
    assert sens.main(["--workdir", str(tmp_path), "--episodes", "1"]) == 2
    assert "--episodes 1: expected 2 or more" in capsys.readouterr().err
    assert sens.main(["--workdir", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert "nothing" in err and "config.yaml" in err
    assert not (tmp_path / "sensitivity.json").exists()
