"""Camera ablation: the sky rig renders no ground, blank hands the planner zeros, and neither
changes anything else of an episode."""

import dataclasses

import numpy as np
import pytest

from jparking.config import load_config
from jparking.eval import cli as evaluate
from jparking.eval.closed_loop import (SKY_PITCH_DEG, EpisodeSpec, other_lot_spec, resolve_episode, run_episodes,
                                       sky_camera_config)
from jparking.eval.planners import StraightLinePlanner
from jparking.geometry import CAMERAS, load_camera_config
from jparking.sim.renderer import Renderer
from jparking.sim.scene import generate_scene

CFG = load_config("configs/tiny.yaml", ["sim.render_size=[96,54]"])
SEED = CFG.eval.seed + 3


class LookingStraightLine(StraightLinePlanner):
    """The straight-line planner, but one that is shown the images; it keeps every observation."""

    needs_images = True

    def __init__(self):
        super().__init__(length=2.0)
        self.seen = []

    def plan(self, observations):
        self.seen.extend(observations)
        return super().plan(observations)


def _start(scene):
    return (float(scene.target.center[0]) + 5.0, 0.0, 0.0)


def test_sky_rig_pitches_every_camera_and_keeps_the_rest():
    nominal = load_camera_config(CFG.sim.camera_config)
    sky = sky_camera_config(nominal)
    for cam in CAMERAS:
        assert sky[cam]["extrinsics"]["pitch"] == SKY_PITCH_DEG == -85.0
        for key in ("x", "y", "z", "roll", "yaw"):
            assert sky[cam]["extrinsics"][key] == nominal[cam]["extrinsics"][key]
        assert sky[cam]["intrinsics"] == nominal[cam]["intrinsics"]
        assert nominal[cam]["extrinsics"]["pitch"] != -85.0  # the nominal rig is left as it was


def test_sky_rig_renders_no_ground():
    scene = generate_scene(SEED, "A", CFG.sim, kind="ground")
    pose = np.array(_start(scene))
    nominal = Renderer(scene, load_camera_config(""), render_size=(96, 54))
    sky = Renderer(scene, sky_camera_config(load_camera_config("")), render_size=(96, 54))
    # Pixel groups by textured plane (0 = the ground): every nominal camera sees the ground, no
    # camera of the sky rig has a single ground pixel.
    assert all(any(e[0] == 0 for e in c["entries"]) for c in nominal.cams)
    assert all(not c["entries"] for c in sky.cams)
    a, b = nominal.render(pose).astype(float), sky.render(pose).astype(float)
    assert np.abs(a - b).mean() > 40.0  # grey levels: a different picture, not a nudge
    # Sky: smooth and bluish everywhere, unlike the asphalt, cars and markings seen sighted.
    assert b[..., 2].mean() > b[..., 0].mean() + 10.0
    assert b.std(axis=(1, 2)).max() < a.std(axis=(1, 2)).min()


def test_ablation_changes_only_the_images_the_planner_gets():
    scene = generate_scene(SEED, "B", CFG.sim)
    spec = EpisodeSpec(0, "B", 0, scene_seed=SEED, start=_start(scene))
    runs = {}
    for mode in ("none", "blank", "sky", "other-lot"):
        planner = LookingStraightLine()
        [res] = run_episodes([dataclasses.replace(spec, ablation=mode)], planner, CFG)
        runs[mode] = (planner.seen, res)
    w, h = CFG.sim.render_size
    first = {m: seen[0].images for m, (seen, _) in runs.items()}
    assert first["blank"].shape == (4, h, w, 3) and first["blank"].dtype == np.uint8
    assert all(not o.images.any() for o in runs["blank"][0])  # every pixel of every re-plan is 0
    nominal = Renderer(scene, load_camera_config(CFG.sim.camera_config), render_size=CFG.sim.render_size)
    sky = Renderer(scene, sky_camera_config(load_camera_config(CFG.sim.camera_config)),
                   render_size=CFG.sim.render_size)
    np.testing.assert_array_equal(first["none"], nominal.render(np.array(spec.start)))
    np.testing.assert_array_equal(first["sky"], sky.render(np.array(spec.start)))
    # Everything else the planner sees, and the episode itself, are those of the sighted run.
    ref_seen, ref = runs["none"]
    for mode in ("blank", "sky", "other-lot"):
        seen, res = runs[mode]
        assert len(seen) == len(ref_seen) > 0
        for o, r in zip(seen, ref_seen):
            assert o.time_s == r.time_s and o.target_yaw_ego == r.target_yaw_ego
            np.testing.assert_array_equal(o.target_ego, r.target_ego)
            np.testing.assert_array_equal(o.pose, r.pose)
        assert res.outcome == ref.outcome
        np.testing.assert_array_equal(res.driven, ref.driven)


def test_other_lot_shows_another_lots_expert_maneuver_as_far_as_the_car_drove():
    scene = generate_scene(SEED, "B", CFG.sim)
    spec = EpisodeSpec(0, "B", 0, side=1, scene_seed=SEED, start=_start(scene), ablation="other-lot")
    other = other_lot_spec(spec)
    assert (other.scene_type, other.side, other.seed, other.scene_seed, other.start) == ("B", 1, SEED, None, None)
    shown, other_start, path = resolve_episode(other, CFG)
    assert shown.seed != scene.seed and path is not None and len(path) > 10
    np.testing.assert_allclose(path[0], other_start, atol=1e-9)
    planner = LookingStraightLine()
    run_episodes([spec], planner, CFG)
    renderer = Renderer(shown, load_camera_config(CFG.sim.camera_config), render_size=CFG.sim.render_size)
    seen = planner.seen
    np.testing.assert_array_equal(seen[0].images, renderer.render(path[0]))  # at rest: the other lot's start
    # The straight-line planner drives straight: the distance driven is how far the car is from
    # its start. Each later view is the other lot's expert pose that far along its maneuver
    # (its poses lie every sim.path_step m; the odometry's sum of |v| dt within two of them).
    step = CFG.sim.path_step
    moved = [o for o in seen if np.hypot(*(o.pose[:2] - seen[0].pose[:2])) > 3 * step]
    assert moved, "the car never moved"
    for o in moved:
        driven = float(np.hypot(*(o.pose[:2] - seen[0].pose[:2])))
        k = int(round(driven / step))
        candidates = range(max(k - 2, 0), min(k + 3, len(path)))
        assert any(np.array_equal(o.images, renderer.render(path[j])) for j in candidates), driven
    # None of it is this lot seen from the car.
    own = Renderer(scene, load_camera_config(CFG.sim.camera_config), render_size=CFG.sim.render_size)
    assert np.abs(seen[-1].images.astype(float) - own.render(seen[-1].pose).astype(float)).mean() > 10.0
    # A drawn episode's other lot is of its own scene type and none of the first episodes' lots.
    drawn = EpisodeSpec(2, "C", CFG.eval.seed, side=-1)
    lots = {resolve_episode(EpisodeSpec(i, "C", CFG.eval.seed), CFG)[0].seed for i in range(3)}
    other_scene = resolve_episode(other_lot_spec(drawn), CFG)[0]
    assert other_scene.scene_type == "C" and other_scene.seed not in lots


def test_bad_ablation_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="ablation = 'dark'"):
        EpisodeSpec(0, "A", 0, ablation="dark")
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--ablate", "sky",
                        "--out", str(tmp_path)])
    assert rc == 2 and "--ablate needs --planner model" in capsys.readouterr().err
    rc = evaluate.main(["--planner", "expert", "--config", "configs/tiny.yaml", "--blind-check", "other-lot",
                        "--out", str(tmp_path)])
    assert rc == 2 and "--blind-check needs --planner model" in capsys.readouterr().err
    rc = evaluate.main(["--workdir", str(tmp_path), "--ablate", "blank", "--blind-check", "sky",
                        "--out", str(tmp_path)])
    assert rc == 2 and "exclude each other" in capsys.readouterr().err
    from jparking.eval import run_evaluation
    with pytest.raises(ValueError, match="does not look at the cameras"):
        run_evaluation(CFG, "expert", None, tmp_path, episodes=1, blind_check="blank", gif_episodes=0,
                       progress=False)
