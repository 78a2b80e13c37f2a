import math

import numpy as np
import pytest

from jparking.config import SimConfig
from jparking.geometry import se2_to_ego, wrap_angle
from jparking.sim import expert, vehicle
from jparking.sim.generate import TaskSpec, plan_task
from jparking.sim.scene import generate_scene

CFG = SimConfig()
R_MIN = expert.min_turning_radius(CFG)


def test_dubins_words_reach_their_goal():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q0 = rng.uniform(-5, 5, 3)
        q1 = rng.uniform(-5, 5, 3)
        words = expert.dubins_words(q0, q1, 4.0)
        assert words
        for word, lengths in words:
            seg = expert.Segments(tuple(q0), tuple(word), lengths, 4.0)
            end = seg.end
            assert np.hypot(*(end[:2] - q1[:2])) < 1e-6, word
            assert abs(wrap_angle(end[2] - q1[2])) < 1e-6, word


def _check_path(scene, path, start=None, straight_poses=5):
    goal = scene.target_pose()
    assert np.hypot(*(path[-1, :2] - goal[:2])) < 0.05
    assert abs(wrap_angle(path[-1, 2] - goal[2])) < math.radians(1)
    if start is not None:
        np.testing.assert_allclose(path[0], start, atol=1e-9)
    assert not vehicle.collisions(scene, path, CFG).any()
    d = np.diff(path[:, :2], axis=0)
    ds = np.hypot(d[:, 0], d[:, 1])
    # every path_step metres of arc length (chords are a hair shorter on arcs and wobbles)
    assert np.all(ds[:-1] > CFG.path_step * 0.995) and np.all(ds <= CFG.path_step * 1.005)
    # reverse only: every step goes against the car's heading
    heading = np.stack([np.cos(path[:-1, 2]), np.sin(path[:-1, 2])], -1)
    assert np.all(np.einsum("nd,nd->n", d, heading) < 0)
    # curvature from consecutive poses within the car's limit
    kappa = np.abs(wrap_angle(np.diff(path[:, 2]))) / np.maximum(ds, 1e-9)
    assert kappa[ds > 0.02].max() <= 1.0 / R_MIN * 1.01
    # a final straight inside the slot (at least 0.4 m from the aisle, 0.2 m when re-planning)
    local = scene.target.to_slot_frame(path[-straight_poses:, :2])
    assert np.all(np.abs(local[:, 1]) < 1e-3)
    assert np.all(np.abs(wrap_angle(path[-straight_poses:, 2] - goal[2])) < 1e-6)


@pytest.mark.parametrize("scene_type", ["A", "B", "C"])
def test_expert_paths(scene_type):
    for seed in range(3):
        scene = generate_scene(seed, scene_type, CFG)
        rng = np.random.default_rng(seed)
        for _ in range(20):
            start = expert.sample_start(scene, rng, CFG)
            path = expert.plan_reverse_in(scene, start, CFG, rng=rng)
            if path is not None:
                break
        assert path is not None, (scene_type, seed)
        _check_path(scene, path, start)


def test_side_picks_the_turn_direction():
    scene = generate_scene(0, "A", CFG)
    for side in (1, -1):
        rng = np.random.default_rng(1)
        for _ in range(5):
            start = expert.sample_start(scene, rng, CFG, side=side)
            change = wrap_angle(scene.target_pose()[2] - start[2])
            assert np.sign(change) == side


def test_waypoints_stay_in_the_bev_range():
    for i, st in enumerate("ABC"):
        scene, start, man, frames, _ = plan_task(TaskSpec("train", i, st, 0, "/nonexistent"), CFG)
        change = math.degrees(expert.yaw_change(frames))
        assert 50 <= abs(change) <= 135
        last = len(frames) - 1
        for j in range(len(frames)):
            idx = np.minimum(j + 3 * (1 + np.arange(30)), last)
            local = se2_to_ego(frames[j], frames[idx, :2])
            assert np.abs(local).max() <= 10.0


def test_replans_from_midway_poses():
    """The oracle re-planner: from poses on the way, on or slightly off the first path."""
    for seed, st in ((0, "B"), (1, "C"), (2, "A")):
        scene = generate_scene(seed, st, CFG)
        rng = np.random.default_rng(seed)
        path = None
        while path is None:
            path = expert.plan_reverse_in(scene, expert.sample_start(scene, rng, CFG), CFG, rng=rng)
        for frac, lateral, dyaw in ((0.3, 0.0, 0.0), (0.5, 0.05, 1.0), (0.8, -0.03, -0.5)):
            p = path[int(frac * (len(path) - 1))].copy()
            p[0] += -math.sin(p[2]) * lateral
            p[1] += math.cos(p[2]) * lateral
            p[2] += math.radians(dyaw)
            again = expert.plan_reverse_in(scene, p, CFG)
            assert again is not None, (seed, frac)
            _check_path(scene, again, p, straight_poses=3)


def test_no_maneuver_gives_none():
    scene = generate_scene(0, "B", CFG)
    body = next(b for b in scene.obstacles if b.kind == "car_body")
    inside = np.array([body.center[0], body.center[1], body.yaw])  # inside a parked car
    assert expert.plan_reverse_in(scene, inside, CFG) is None


def test_recovery_tasks_start_displaced_and_end_parked():
    """`sim.recovery_fraction`: about that share of tasks start off a maneuver of the expert,
    displaced and turned within the configured bounds, from where a new collision-free maneuver
    ends on the parked pose; with the default 0 no task is one."""
    import dataclasses

    from jparking.sim.generate import is_recovery_task

    cfg = dataclasses.replace(CFG, recovery_fraction=0.5, recovery_offset_m=0.4, recovery_yaw_deg=12.0)
    specs = [TaskSpec("train", i, "ABC"[i % 3], 0, "/nonexistent") for i in range(12)]
    flags = [is_recovery_task(s, cfg) for s in specs]
    assert 2 <= sum(flags) <= 10
    assert not any(is_recovery_task(s, CFG) for s in specs)
    checked = 0
    for spec, flag in zip(specs, flags):
        scene, start, man, frames, recovered = plan_task(spec, cfg)
        assert recovered <= flag
        if not recovered:
            continue
        checked += 1
        # the start is within the bounds of some pose of the original maneuver
        _, _, _, original, _ = plan_task(spec, CFG)
        d = np.hypot(*(original[:, :2] - start[:2]).T)
        k = int(np.argmin(d))
        assert d[k] <= 0.4 + 0.11  # offset bound + the frame spacing
        assert abs(math.degrees(wrap_angle(start[2] - original[k, 2]))) <= 12.0 + 3.0
        # frames are aligned on the parked pose, so the first lies within one frame step of the start
        assert np.hypot(*(frames[0, :2] - start[:2])) <= cfg.expert_speed / cfg.record_hz + 1e-6
        np.testing.assert_allclose(frames[-1], scene.target_pose(cfg), atol=1e-6)
        assert not vehicle.collisions(scene, frames, cfg, 0.0).any()
    assert checked >= 2


def test_goal_offsets_nearest_first():
    offsets = expert.goal_offsets(0.3, 6.0)
    assert offsets[0] == (0.0, 0.0) and len(offsets) == 25 == len(set(offsets))
    assert {dy for dy, _ in offsets} == {0.0, 0.15, -0.15, 0.3, -0.3}
    assert {dpsi for _, dpsi in offsets} == {0.0, 3.0, -3.0, 6.0, -6.0}
    size = [abs(dy) / 0.3 + abs(dpsi) / 6.0 for dy, dpsi in offsets]
    assert size == sorted(size)
    assert expert.goal_offsets(0.0, 0.0) == [(0.0, 0.0)]
    assert expert.goal_offsets(0.2, 0.0) == [(0.0, 0.0), (0.1, 0.0), (-0.1, 0.0), (0.2, 0.0), (-0.2, 0.0)]


def test_oracle_aims_off_the_parked_pose_only_when_it_must():
    """Askew in the slot's mouth (0.35 m to the side, turned 10°, 1.5 m out) no reverse-in
    maneuver reaches the parked pose; with 0.3 m / 6° of room the oracle reaches one moved
    across the slot, collision-free, whose footprint still lies within the success tolerance."""
    scene = generate_scene(0, "A", CFG)
    slot = scene.target
    goal = scene.target_pose(CFG)
    c, s = math.cos(goal[2]), math.sin(goal[2])
    askew = np.array([goal[0] + 1.5 * c - 0.35 * s, goal[1] + 1.5 * s + 0.35 * c, goal[2] + math.radians(10.0)])
    assert expert.plan_maneuver(scene, askew, CFG) is None
    assert expert.plan_near_goal(scene, askew, CFG) == (None, None)
    man, (dy, dpsi) = expert.plan_near_goal(scene, askew, CFG, 0.3, 6.0)
    assert man is not None and (dy, dpsi) != (0.0, 0.0) and abs(dy) <= 0.3 and abs(dpsi) <= 6.0
    poses = man.sample(0.05)
    np.testing.assert_allclose(poses[0], askew, atol=1e-3)
    end = poses[-1]
    lon, lat = slot.to_slot_frame(end[:2])  # rear axle in the slot's frame
    back = CFG.length / 2 - CFG.rear_overhang
    np.testing.assert_allclose([lon, lat], [-back, dy], atol=1e-3)
    assert abs(math.degrees(wrap_angle(end[2] - slot.yaw)) - dpsi) < 1e-3
    centre_lateral = lat + back * math.sin(end[2] - slot.yaw)
    assert abs(centre_lateral) <= 0.6 and abs(dpsi) <= 10.0
    assert not vehicle.collisions(scene, poses, CFG, expert.MIN_MARGIN).any()
    # from a pose the exact oracle can plan from (half-way along an expert path), the goal is not moved
    rng = np.random.default_rng(0)
    path = None
    while path is None:
        path = expert.plan_reverse_in(scene, expert.sample_start(scene, rng, CFG), CFG, rng=rng)
    start = path[len(path) // 2]
    exact = expert.plan_maneuver(scene, start, CFG)
    man, offset = expert.plan_near_goal(scene, start, CFG, 0.3, 6.0)
    assert exact is not None and offset == (0.0, 0.0) and man.length == pytest.approx(exact.length)


def test_pullout_drives_forward_then_reverses_in_where_nothing_else_does():
    """Turned 25° in the slot's mouth, 1 m out: no reverse-in maneuver, not even with room across
    the slot; the oracle pulls forward on the shortest leg that works and reverses in from there."""
    scene = generate_scene(0, "A", CFG)
    goal = scene.target_pose(CFG)
    c, s = math.cos(goal[2]), math.sin(goal[2])
    askew = np.array([goal[0] + 1.0 * c - 0.2 * s, goal[1] + 1.0 * s + 0.2 * c, goal[2] + math.radians(25.0)])
    assert expert.plan_near_goal(scene, askew, CFG, 0.3, 6.0) == (None, None)
    assert expert.plan_pullout(scene, askew, CFG, 1.0) == (None, None)  # legs of 0.5 and 1 m are not enough
    man, offset = expert.plan_pullout(scene, askew, CFG, 3.0)
    assert offset == (0.0, 0.0) and man.leg.length in expert.pullout_legs(3.0)
    assert expert.pullout_legs(3.0) == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    # no shorter leg of any kind works
    shorter = [(L, k) for L in expert.pullout_legs(man.leg.length - 0.5) for k in "SLR"]
    for length, kind in shorter:
        leg = expert.Segments(tuple(askew), (kind,), (length,), R_MIN * expert.RADIUS_SCALES[0])
        assert expert.plan_near_goal(scene, leg.end, CFG, 0.0, 0.0) == (None, None) or \
            vehicle.collisions(scene, leg.poses(np.arange(0.0, length, 0.05)), CFG, expert.MIN_MARGIN).any()
    poses = man.sample(CFG.path_step)
    np.testing.assert_allclose(poses[0], askew, atol=1e-9)
    np.testing.assert_allclose(poses[-1], goal, atol=1e-6)
    assert man.length == pytest.approx(man.leg.length + man.rest.length)
    assert not vehicle.collisions(scene, poses, CFG, 0.0).any()
    # forward along the heading up to the cusp, against it after
    d = np.diff(poses[:, :2], axis=0)
    along = np.einsum("nd,nd->n", d, np.stack([np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])], -1))
    n_leg = int(np.sum(along > 0))
    assert np.all(along[:n_leg] > 0) and np.all(along[n_leg:] < 0)
    assert np.hypot(*d[:n_leg].T).sum() == pytest.approx(man.leg.length, abs=1e-6)
    ds = np.hypot(*d.T)
    assert ds.max() <= CFG.path_step * 1.005


def _approach_keeps(scene, man, clearance):
    approach = man.poses(np.arange(0.0, man.length - man.straight, 0.05))
    return not vehicle.collisions(scene, approach, CFG, clearance).any()


def test_expert_clearance_keeps_room_on_the_approach():
    """`sim.expert_clearance`: from starts where the plain expert's approach passes within 0.3 m
    of a neighbour or a wall, the expert seeking clearance keeps 0.3 m and still parks; where no
    candidate keeps any of the clearances it settles for the plain margin."""
    wide = SimConfig(expert_clearance=(0.5, 0.4, 0.3, 0.2))
    for st, seed in (("B", 4), ("B", 8), ("C", 2), ("C", 3), ("C", 1)):
        scene = generate_scene(seed, st, CFG)
        start = expert.sample_start(scene, np.random.default_rng(seed), CFG)
        plain = expert.plan_maneuver(scene, start, CFG)
        roomy = expert.plan_maneuver(scene, start, wide)
        assert not _approach_keeps(scene, plain, 0.3), (st, seed)
        _check_path(scene, roomy.sample(CFG.path_step), start, straight_poses=3)
        assert _approach_keeps(scene, roomy, 0.3) == (seed != 1), (st, seed)
        assert _approach_keeps(scene, roomy, expert.MARGIN)
    # the generator's draws (with an rng) keep it as well
    scene = generate_scene(4, "B", CFG)
    rng = np.random.default_rng(4)
    start = expert.sample_start(scene, rng, CFG)
    assert _approach_keeps(scene, expert.plan_maneuver(scene, start, wide, rng=rng), 0.3)


def test_without_variation_the_generator_plans_as_the_oracle():
    """`sim.expert_variation: false`: every task's maneuver is the oracle's (no draw, no wobble)
    from its start, a radius of the fixed list; with the default the draws give other radii."""
    import dataclasses

    plain = dataclasses.replace(CFG, expert_variation=False)
    # tasks 15 and 20 are two whose default maneuver is the human-like draw (its radius drawn,
    # a wobble added); most lots leave the draw no room and take the fixed search's first
    specs = [TaskSpec("train", i, "ABC"[i % 3], 0, "/nonexistent") for i in (0, 1, 2, 15, 20)]
    fixed = {round(q * R_MIN, 9) for q in expert.RADIUS_SCALES}
    drawn = []
    for spec in specs:
        scene, start, man, frames, _ = plan_task(spec, plain)
        oracle = expert.plan_maneuver(scene, start, plain, rng=None)
        assert (man.radius, man.straight, man.length) == (oracle.radius, oracle.straight, oracle.length)
        assert not any(man.wobble) and round(man.radius, 9) in fixed
        np.testing.assert_allclose(frames[-1], scene.target_pose(plain), atol=1e-9)
        default = plan_task(spec, CFG)[2]
        drawn.append(round(default.radius, 9) not in fixed and any(default.wobble))
    assert any(drawn)  # the default does draw where there is room


def test_with_the_steering_reserve_no_task_turns_at_the_cars_full_lock():
    """`sim.expert_steer_reserve`: the generator plans for the oracle's car (3° of steering
    short of the car's), so no task's arcs are tighter than that car's minimum radius; at the
    default the shortest candidate turns at the car's own full lock in most lots."""
    import dataclasses

    from jparking.sim.expert import EXPERT_STEER_RESERVE_DEG

    reserved = dataclasses.replace(CFG, expert_steer_reserve=True)
    r_reserve = CFG.wheelbase / math.tan(math.radians(CFG.max_steer_deg - EXPERT_STEER_RESERVE_DEG))
    specs = [TaskSpec("train", i, "ABC"[i % 3], 0, "/nonexistent") for i in range(6)]
    at_full_lock = 0
    for spec in specs:
        scene, start, man, frames, _ = plan_task(spec, reserved)
        assert man.radius >= r_reserve - 1e-9
        np.testing.assert_allclose(frames[-1], scene.target_pose(reserved), atol=1e-9)
        # heading change per metre along the sampled path stays within 1 / r_reserve
        poses = man.poses(np.linspace(0.0, man.length, 400))
        ds = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
        turn = np.abs(wrap_angle(np.diff(poses[:, 2])))
        assert np.all(turn <= ds / r_reserve * 1.02 + 1e-6)
        at_full_lock += abs(plan_task(spec, CFG)[2].radius - R_MIN) < 1e-9
    assert at_full_lock >= 3
