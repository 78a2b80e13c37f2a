"""Closed-loop learning (jparking.train.dagger): roll-outs on training worlds, the oracle's labels
written as reference-layout tasks, beta-mixing, and a labelling killed mid-way that resumes to the
same bytes."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jparking.config import ConfigError, DaggerConfig, load_config
from jparking.data.reader import read_task
from jparking.eval.metrics import OUTCOMES
from jparking.eval.planners import ExpertPlanner, StraightLinePlanner
from jparking.sim.scene import Scene
from jparking.train import dagger
from tests._datasets import digest

REPO = Path(__file__).resolve().parents[2]
# Low render resolution keeps the labelling fast; the layout is the same at any size.
SETS = ["sim.render_size=[96, 54]", "dagger.rollout_episodes=3", "dagger.states_per_episode=2",
        "dagger.min_maneuver_m=0.5"]


def _cfg(*extra):
    return load_config(REPO / "configs" / "tiny.yaml", [*SETS, *extra])


@pytest.fixture(scope="module")
def rollouts():
    """Three real closed-loop roll-outs on training-split worlds of a planner that reverses
    straight and never turns in (so it visits states the expert never would)."""
    cfg = _cfg()
    return cfg, dagger.rollout(cfg, StraightLinePlanner(), k=1, progress=False)


def test_rollouts_are_on_training_worlds(rollouts):
    from jparking.sim.generate import SPLITS

    cfg, eps = rollouts
    assert len(eps) == 3
    for ep in eps:
        # the generator's seed space of the train split: no validation or evaluation lot has it
        assert ep["scene"]["seed"] % 4 == SPLITS["train"]
        poses = np.asarray(ep["plan_poses"])
        assert poses.shape[1] == 4 and len(poses) >= 2
        assert poses[0, 3] == 0.0 and np.all(np.diff(poses[:, 3]) > 0)


def test_select_states():
    assert dagger.select_states(1, 3) == []  # only the start: nothing new
    assert dagger.select_states(3, 5) == [1, 2]
    # re-plans 1..11 offered: first, middle (the 6th of 11) and last; never the start (0)
    assert dagger.select_states(12, 3) == [1, 6, 11]
    # then the rest, latest first, for when the oracle cannot plan from a pick
    assert dagger.candidate_order(6, 2) == [1, 5, 4, 3, 2]


def test_roll_outs_that_did_not_park_can_be_labelled_more_densely(rollouts, tmp_path):
    _, eps = rollouts
    parked, crashed = dict(eps[0], outcome="success"), dict(eps[1], outcome="collision")
    for per_failure, want in ((0, [2, 2]), (5, [2, 5])):
        cfg = _cfg(f"dagger.states_per_failed_episode={per_failure}")
        jobs = dagger.label_jobs(cfg, [parked, crashed], 1, tmp_path)
        assert [j.n for j in jobs] == want
        # every re-plan after the start is still a candidate, in the same order
        assert [c[0] for c in jobs[1].candidates] == dagger.candidate_order(len(crashed["plan_poses"]), want[1])


def test_chosen_round_is_the_best_on_the_validation_worlds_or_the_last():
    recs = [{"round": 0, "psr": 73.3}, {"round": 1, "psr": 60.0}, {"round": 2, "psr": 66.7}]
    assert dagger.chosen_round(recs) == 0  # a round that made it worse is not evaluated
    assert dagger.chosen_round([{"round": 0, "psr": 70.0}, {"round": 1, "psr": 70.0}]) == 1  # tie: later
    assert dagger.chosen_round([{"round": 0, "psr": 50.0}]) == 0
    with pytest.raises(ValueError, match="no round records"):
        dagger.chosen_round([])
    # dagger.choose: last takes the last round whatever the validation worlds say
    assert dagger.chosen_round(recs, "last") == 2
    assert dagger.chosen_round([{"round": 1, "psr": 40.0}, {"round": 0, "psr": 90.0}], "last") == 1
    with pytest.raises(ValueError, match="choose = 'first'"):
        dagger.chosen_round(recs, "first")
    with pytest.raises(ConfigError, match=r"choose = 'first': expected one of \['best', 'last'\]"):
        DaggerConfig(choose="first")


def _save_best(run, variables):
    from jparking.train.checkpoint import RunCheckpoints

    ckpts = RunCheckpoints(run)
    ckpts.save_best(0, variables, {"step": np.int32(0)}, {"note": "by hand"}, val_loss=1.0)
    ckpts.wait()
    ckpts.close()


def test_interpolated_round_by_hand_and_of_different_networks(tmp_path):
    """Round 1 stands as 0.25·round 0 + 0.75·its own, in real orbax files; round 0, or a = 1,
    is the round's best checkpoint itself; two networks that differ are an error naming both."""
    import orbax.checkpoint as ocp

    from jparking.errors import UserError
    from jparking.train.checkpoint import resolve_checkpoint

    w0 = {"params": {"w": np.array([[1.0, 2.0, 3.0]], np.float32)}, "batch_stats": {"m": np.array([4.0], np.float32)}}
    w1 = {"params": {"w": np.array([[5.0, 6.0, 11.0]], np.float32)}, "batch_stats": {"m": np.array([0.0], np.float32)}}
    _save_best(dagger.round_dir(tmp_path, 0), w0)
    _save_best(dagger.round_dir(tmp_path, 1), w1)
    cfg = _cfg("dagger.interpolate=0.75")
    assert dagger.interpolate_round(cfg, tmp_path, 0) == resolve_checkpoint(dagger.round_dir(tmp_path, 0), "best")
    assert dagger.interpolate_round(_cfg("dagger.interpolate=1.0"), tmp_path, 1) \
        == resolve_checkpoint(dagger.round_dir(tmp_path, 1), "best")
    out = dagger.interpolate_round(cfg, tmp_path, 1)
    assert out == tmp_path / "round_01" / "interpolated_0.75"
    ckptr = ocp.StandardCheckpointer()
    got = ckptr.restore(out / "variables")
    ckptr.close()
    np.testing.assert_array_equal(got["params"]["w"], [[4.0, 5.0, 9.0]])  # 0.25·(1, 2, 3) + 0.75·(5, 6, 11)
    np.testing.assert_array_equal(got["batch_stats"]["m"], [1.0])
    assert got["params"]["w"].dtype == np.float32

    other = tmp_path / "other"
    _save_best(dagger.round_dir(other, 0), w0)
    _save_best(dagger.round_dir(other, 1), {**w1, "params": {"w": np.zeros((2, 3), np.float32)}})
    with pytest.raises(UserError, match="different networks") as e:
        dagger.interpolate_round(cfg, other, 1)
    assert str(dagger.round_dir(other, 0)) in str(e.value) and str(dagger.round_dir(other, 1)) in str(e.value)
    assert not (dagger.round_dir(other, 1) / "interpolated_0.75").exists()


def test_labelled_tasks_start_at_the_visited_pose_and_end_parked(rollouts, tmp_path):
    cfg, eps = rollouts
    jobs = dagger.label_jobs(cfg, eps, 1, tmp_path)
    # one more roll-out whose first candidate is inside an obstacle: the oracle must refuse it
    # and the next candidate take its place
    scene = Scene.from_dict(eps[1]["scene"])
    from jparking.sim.vehicle import obstacle_rects
    cx, cy = obstacle_rects(scene)[0].mean(axis=0)  # the centre of the first obstacle's footprint
    bad = dagger.LabelJob(jobs[1].folder, "dagger_r01_e0099", eps[1]["scene"],
                          ((1, float(cx), float(cy), 0.0, 1.0), *jobs[1].candidates), 1, jobs[1].info)
    got = dagger.label(cfg, [*jobs, bad], workers=1, progress=False)
    c = got["counts"]
    assert sum(c.values()) == got["states"] >= len(jobs) + 1
    assert c["in collision"] >= 1
    assert c["written"] == len(got["tasks"]) >= 3, c
    assert any("dagger_r01_e0099_s" in t for t in got["tasks"])  # the refused state gave way
    per_episode = {}
    for t in got["tasks"]:
        per_episode.setdefault(Path(t).name.split("_s")[0], []).append(t)
    assert all(len(v) <= cfg.dagger.states_per_episode for v in per_episode.values())
    for task in map(Path, got["tasks"]):
        info = json.loads((task / "scene.json").read_text())
        first = json.loads((task / "measurements" / "0000.json").read_text())
        frames = sorted((task / "measurements").glob("*.json"))
        last = json.loads(frames[-1].read_text())
        vx, vy, vyaw = info["visited_pose"]
        assert (first["x"], first["y"]) == (vx, vy) and math.isclose(first["yaw"], math.degrees(vyaw))
        tx, ty, tyaw = info["target_pose"]
        assert math.hypot(last["x"] - tx, last["y"] - ty) < 1e-3
        assert abs((last["yaw"] - math.degrees(tyaw) + 180) % 360 - 180) < 0.01
        assert info["dagger_round"] == 1 and info["rollout_outcome"] in OUTCOMES
        samples, skips = read_task(task, cfg.data)
        assert skips == [] and len(samples) >= 1
        # the first sample is the visited state: its target is the slot seen from there
        s0 = samples[0]
        c0, s0_ = math.cos(vyaw), math.sin(vyaw)
        dx, dy = tx - vx, ty - vy
        assert np.allclose(s0.target, [c0 * dx + s0_ * dy, -s0_ * dx + c0 * dy], atol=1e-4)


def _askew_job(cfg, tmp_path, out_m, lateral_m, yaw_deg):
    """A labelling job of one state in lot 0 of scene A: the parked pose moved `out_m` out of
    the slot along its axis and `lateral_m` across it, turned by `yaw_deg`. Returns (scene, the
    parked pose, that state, the job)."""
    from jparking.sim.scene import generate_scene

    scene = generate_scene(0, "A", cfg.sim)
    goal = scene.target_pose(cfg.sim)
    c, s = math.cos(goal[2]), math.sin(goal[2])
    askew = (goal[0] + out_m * c - lateral_m * s, goal[1] + out_m * s + lateral_m * c, goal[2] + math.radians(yaw_deg))
    job = dagger.LabelJob(str(tmp_path / "train" / "scene_A"), "dagger_r01_e0000", scene.to_dict(),
                          ((1, *askew, 1.0),), 1, {"split": "train", "dagger_round": 1})
    return scene, goal, askew, job


def test_oracle_labels_askew_states_with_a_moved_goal(tmp_path):
    """A car askew in the slot's mouth: the exact oracle skips it; given room across the slot
    it writes a task whose last frame (and parking goal) is the parked pose moved by the
    recorded offset, which the reader reads."""
    cfg = _cfg()
    scene, goal, _, job = _askew_job(cfg, tmp_path, out_m=1.5, lateral_m=0.35, yaw_deg=10.0)
    exact = dagger.label(cfg, [job], workers=1, progress=False)
    assert exact["counts"]["no oracle maneuver"] == 1 and exact["tasks"] == []
    room = _cfg("dagger.oracle_lateral_m=0.3", "dagger.oracle_yaw_deg=6")
    got = dagger.label(room, [job], workers=1, progress=False)
    assert got["counts"]["written"] == got["counts"]["written with a moved goal"] == 1
    task = Path(got["tasks"][0])
    info = json.loads((task / "scene.json").read_text())
    dy, dpsi = info["goal_offset"]["lateral_m"], info["goal_offset"]["yaw_deg"]
    assert (dy, dpsi) != (0.0, 0.0) and abs(dy) <= 0.3 and abs(dpsi) <= 6.0
    frames = sorted((task / "measurements").glob("*.json"))
    last = json.loads(frames[-1].read_text())
    park = json.loads((task / "parking_goal" / "0001.json").read_text())
    assert (park["x"], park["y"]) == (last["x"], last["y"])
    # the last frame in the slot's frame: the parked rear axle moved dy across, turned dpsi
    back = cfg.sim.length / 2 - cfg.sim.rear_overhang
    lon, lat = scene.target.to_slot_frame(np.array([last["x"], last["y"]]))
    np.testing.assert_allclose([lon, lat], [-back, dy], atol=2e-3)
    assert abs((park["yaw"] - math.degrees(goal[2]) - dpsi + 180) % 360 - 180) < 0.05
    samples, skips = read_task(task, cfg.data)
    assert skips == [] and len(samples) >= 1


def test_oracle_pulls_forward_where_no_reverse_in_maneuver_exists(tmp_path):
    """Turned 25° in the slot's mouth: skipped by the reverse-only oracle; with a forward leg
    allowed, a task whose frames pull forward from the visited pose and reverse into the
    parked pose, read back with no skips, and whose first sample's points turn back once —
    the cusp that the controller reads from the points (`path_directions`)."""
    from jparking.sim.controller import path_directions

    cfg = _cfg()
    _, goal, askew, job = _askew_job(cfg, tmp_path, out_m=1.0, lateral_m=0.2, yaw_deg=25.0)
    assert dagger.label(cfg, [job], workers=1, progress=False)["counts"]["no oracle maneuver"] == 1
    pull = _cfg("dagger.oracle_pullout_m=3", "eval.plan_directions=path")
    got = dagger.label(pull, [job], workers=1, progress=False)
    assert got["counts"]["written"] == got["counts"]["written with a forward leg"] == 1
    task = Path(got["tasks"][0])
    leg = json.loads((task / "scene.json").read_text())["forward_leg_m"]
    assert 0 < leg <= 3
    frames = [json.loads(f.read_text()) for f in sorted((task / "measurements").glob("*.json"))]
    xy = np.array([[f["x"], f["y"]] for f in frames])
    np.testing.assert_allclose(xy[0], askew[:2], atol=1e-6)
    np.testing.assert_allclose(xy[-1], goal[:2], atol=1e-3)
    heading = math.radians(frames[0]["yaw"])
    assert (xy[1] - xy[0]) @ (math.cos(heading), math.sin(heading)) > 0  # the first step drives forward
    samples, skips = read_task(task, cfg.data)
    assert skips == [] and samples[0].frame == 0
    first = samples[0]
    points = np.concatenate([np.zeros((1, 2)), first.points[:first.num_points]])
    dirs = path_directions(points)
    assert dirs[0] == 1 and dirs[-1] == -1 and np.count_nonzero(np.diff(dirs)) == 1


def test_mixing_picks_the_oracle_with_probability_beta(rollouts):
    from jparking.eval.closed_loop import _Episode, make_episodes

    cfg, _ = rollouts
    specs = make_episodes(cfg, 6, seed=cfg.dagger.seed, split="train")
    obs = [_Episode(s, cfg, False, False).observe(False) for s in specs]
    oracle = ExpertPlanner(cfg.sim)
    straight = StraightLinePlanner()
    want_oracle = oracle.plan(obs)
    want_straight = straight.plan(obs)
    same = lambda a, b: (a is None and b is None) or (a is not None and b is not None and np.array_equal(a.xy, b.xy))
    for beta, expect in ((1.0, want_oracle), (0.0, want_straight)):
        got = dagger.MixedPlanner(straight, oracle, beta, seed=3).plan(obs)
        assert all(same(g, w) for g, w in zip(got, expect))
    half = dagger.MixedPlanner(straight, oracle, 0.5, seed=3)
    a, b = half.plan(obs), half.plan(obs)
    assert all(same(x, y) for x, y in zip(a, b))  # reproducible draws


_LABEL = """
import json, sys
from jparking.config import ConfigError, DaggerConfig, load_config
from jparking.train import dagger
cfg = load_config(sys.argv[1], json.loads(sys.argv[2]))
eps = json.loads(open(sys.argv[3]).read())
dagger.label(cfg, dagger.label_jobs(cfg, eps, 1, sys.argv[4]), workers=1, progress=False)
"""


def test_killed_labelling_resumes_to_the_same_dataset(rollouts, tmp_path):
    cfg, eps = rollouts
    (tmp_path / "eps.json").write_text(json.dumps(eps))
    args = [sys.executable, "-c", _LABEL, str(REPO / "configs" / "tiny.yaml"), json.dumps(SETS),
            str(tmp_path / "eps.json")]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    subprocess.run(args + [str(tmp_path / "whole")], check=True, env=env, timeout=300)
    whole = digest(tmp_path / "whole")
    assert sum(1 for k in whole if k.endswith("scene.json")) >= 2

    killed = tmp_path / "killed"
    proc = subprocess.Popen(args + [str(killed)], env=env)
    deadline = time.time() + 240
    while time.time() < deadline and not list(killed.glob("train/*/*/scene.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 0 < len(list(killed.glob("train/*/*/scene.json"))) < sum(1 for k in whole if k.endswith("scene.json"))
    subprocess.run(args + [str(killed)], check=True, env=env, timeout=300)
    assert not list(killed.rglob("*.partial"))
    assert digest(killed) == whole
