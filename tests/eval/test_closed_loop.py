"""Closed-loop episodes: outcomes of planners that cannot park, and the expert upper bound."""

import dataclasses
import math
import time

import numpy as np
import pytest

from jparking.config import load_config
from jparking.eval.closed_loop import EpisodeSpec, make_episodes, run_episodes, slot_errors
from jparking.eval.metrics import closed_loop_metrics
from jparking.eval.planners import ExpertPlanner, StraightLinePlanner
from jparking.sim.scene import generate_scene

CFG = load_config("configs/tiny.yaml")
SEED = CFG.eval.seed + 1


def _occupied_neighbour(scene):
    """A slot beside the target (same row) holding a parked car."""
    t = scene.target
    for s in scene.slots:
        if s.row == t.row and abs(s.index - t.index) == 1:
            for o in scene.obstacles:
                if o.kind == "car_body" and np.all(np.abs(s.to_slot_frame(np.array(o.center))) < (s.depth / 2, s.width / 2)):
                    return s
    raise AssertionError("scene B without a parked neighbour")


def test_straight_line_does_not_park_and_stops_outside_the_slot():
    scene = generate_scene(SEED, "B", CFG.sim)
    # In the aisle beyond the target slot, heading along the aisle: reversing straight passes the
    # slot's mouth without ever turning in.
    start = (scene.target.center[0] + 5.0, 0.0, 0.0)
    [res] = run_episodes([EpisodeSpec(0, "B", 0, scene_seed=SEED, start=start)], StraightLinePlanner(length=4.0), CFG)
    assert res.outcome.outcome == "no_slot"
    assert np.linalg.norm(res.driven[-1, :2] - (start[0] - 4.0, 0.0)) < 0.1  # stopped at the line's end
    assert res.outcome.time_s < 8.0 and len(res.plans) == 1


def test_reversing_into_a_parked_neighbour_is_a_collision():
    scene = generate_scene(SEED, "B", CFG.sim)
    n = _occupied_neighbour(scene)
    # Nose-out in front of the occupied slot, rear bumper 1 m from its mouth.
    d = n.depth / 2 + 1.0 + CFG.sim.rear_overhang
    start = (n.center[0] + d * math.cos(n.yaw), n.center[1] + d * math.sin(n.yaw), n.yaw)
    specs = [EpisodeSpec(0, "B", 0, scene_seed=SEED, start=start),
             EpisodeSpec(1, "B", 0, scene_seed=SEED, start=(scene.target.center[0] + 5.0, 0.0, 0.0))]
    res = run_episodes(specs, StraightLinePlanner(length=4.0), CFG)  # two episodes in lockstep
    assert [r.outcome.outcome for r in res] == ["collision", "no_slot"]
    assert 1.0 < res[0].outcome.time_s < 4.0


def test_slot_errors_of_the_target_pose_are_zero():
    scene = generate_scene(SEED, "C", CFG.sim)
    lat, lon, yaw = slot_errors(scene, scene.target_pose(CFG.sim), CFG)
    assert abs(lat) < 1e-9 and abs(lon) < 1e-9 and abs(yaw) < 1e-9


def test_episodes_are_held_out_and_cycle_scenes_and_sides():
    specs = make_episodes(CFG, 6, ("A", "B", "C"))
    assert [s.scene_type for s in specs] == list("ABCABC")
    assert [s.side for s in specs] == [1, 1, 1, -1, -1, -1]
    assert all(s.seed == CFG.eval.seed for s in specs)
    with pytest.raises(ValueError, match="scenes"):
        make_episodes(CFG, 3, ("D",))


def test_expert_parks_at_least_98_percent_of_51_episodes():
    """The oracle through the car and the controller: proves car, controller and success test."""
    specs = make_episodes(CFG, 51, ("A", "B", "C"))
    t0 = time.perf_counter()
    results = run_episodes(specs, ExpertPlanner(CFG.sim), CFG)
    wall = time.perf_counter() - t0
    m = closed_loop_metrics([r.outcome for r in results])
    failures = [(r.spec.index, r.outcome.outcome) for r in results if r.outcome.outcome != "success"]
    assert m["psr"] >= 98.0, failures
    assert m["ape_m"] < 0.1 and m["aoe_deg"] < 2.0 and m["aps"] > 90.0
    for scene in "ABC":  # both sides of the slot, every scene type
        assert {r.spec.side for r in results if r.spec.scene_type == scene} == {1, -1}
    print(f"expert: {len(specs)} episodes in {wall:.1f} s, PSR {m['psr']:.1f}%")


def test_worker_pool_gives_the_same_outcomes_as_one_process():
    from jparking.eval.evaluate import run_closed_loop

    specs = make_episodes(CFG, 4, ("B", "C"), seed=CFG.eval.seed + 7)
    one = run_closed_loop(CFG, "expert", None, specs, workers=1, gif_episodes=0, progress=False)
    two = run_closed_loop(CFG, "expert", None, specs, workers=2, gif_episodes=0, progress=False)
    assert [r.spec.index for r in two] == [0, 1, 2, 3]
    assert [r.outcome for r in one] == [r.outcome for r in two]


def test_blind_check_chunks_follow_their_sighted_chunks():
    from jparking.eval.evaluate import episode_chunks

    specs = make_episodes(CFG, 10, seed=CFG.eval.seed)
    blind = [dataclasses.replace(s, ablation="sky") for s in specs]
    chunks = episode_chunks(specs + blind, 4)
    # never a chunk mixing sighted and ablated episodes; each sighted chunk then its blind twin
    assert [(off, [s.index for s in c], c[0].ablation) for off, c in chunks] == [
        (0, [0, 1, 2, 3], "none"), (10, [0, 1, 2, 3], "sky"), (4, [4, 5, 6, 7], "none"), (14, [4, 5, 6, 7], "sky"),
        (8, [8, 9], "none"), (18, [8, 9], "sky")]
    assert [off for off, _ in episode_chunks(specs, 4)] == [0, 4, 8]
