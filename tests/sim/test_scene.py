import json

import numpy as np
import pytest

from jparking.config import SimConfig
from jparking.sim.scene import Box, Scene, generate_scene, rects_overlap


@pytest.mark.parametrize("scene_type", ["A", "B", "C"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_is_exact(scene_type, seed):
    s = generate_scene(seed, scene_type, SimConfig())
    again = Scene.from_dict(json.loads(json.dumps(s.to_dict())))
    assert again == s
    assert again.to_dict() == s.to_dict()


def test_same_seed_same_scene_and_types_differ():
    assert generate_scene(3, "B") == generate_scene(3, "B")
    assert generate_scene(3, "B") != generate_scene(4, "B")


def test_unknown_type_is_an_error():
    with pytest.raises(ValueError, match="scene_type"):
        generate_scene(0, "D")


def _neighbours(s):
    t = s.target
    return [sl for sl in s.slots if sl.row == t.row and abs(sl.index - t.index) == 1]


def _occupied(s, slot):
    c = slot.corners
    lo, hi = c.min(0), c.max(0)
    return any(b.kind == "car_body" and np.all((np.asarray(b.center) > lo) & (np.asarray(b.center) < hi))
               for b in s.obstacles)


@pytest.mark.parametrize("seed", range(6))
def test_scene_types_and_ranges(seed):
    for kind in ("ground", "underground"):
        a = generate_scene(seed, "A", kind=kind)
        assert a.kind == kind
        assert not any(_occupied(a, n) for n in _neighbours(a))
        # no pillar or obstacle within 1 m of the target slot's sides in scene A
        t = a.target
        assert a.feature == ""
        for b in a.obstacles:
            if b.kind in ("pillar", "obstacle"):
                local = t.to_slot_frame(b.corners)
                near = (np.abs(local[:, 0]) < t.depth / 2 + 0.3) & (np.abs(local[:, 1]) < t.width / 2 + 1.0)
                assert not near.any(), (seed, kind, b)
        b_scene = generate_scene(seed, "B", kind=kind)
        assert any(_occupied(b_scene, n) for n in _neighbours(b_scene))
        c = generate_scene(seed, "C", kind=kind)
        assert c.feature in ("side_wall", "back_wall", "obstacle", "pillar")
        for s in (a, b_scene, c):
            assert 2.4 <= s.target.width <= 2.8 and 5.0 <= s.target.depth <= 5.6
            assert 5.5 <= s.aisle_width <= 7.0 and 0.1 <= s.line_width <= 0.2
            assert (s.ceiling_height > 0) == (kind == "underground")


@pytest.mark.parametrize("seed", range(4))
def test_objects_do_not_overlap(seed):
    """The renderer's depth order needs disjoint object footprints."""
    for t in "ABC":
        s = generate_scene(seed, t)
        mains = [b for b in s.obstacles if b.kind not in ("car_cabin", "wheels")]
        for i, a in enumerate(mains):
            for b in mains[i + 1:]:
                if a.kind == b.kind == "wall":
                    continue  # walls may touch at corners
                assert not rects_overlap(a, b), (seed, t, a.kind, b.kind)


def test_target_pose_centres_the_car():
    cfg = SimConfig()
    s = generate_scene(0, "A", cfg)
    x, y, yaw = s.target_pose()
    centre = np.array([x, y]) + (cfg.length / 2 - cfg.rear_overhang) * np.array([np.cos(yaw), np.sin(yaw)])
    np.testing.assert_allclose(centre, s.target.center, atol=1e-9)
    assert yaw == s.target.yaw
    # nose out: the heading points from the slot to the aisle (y = 0)
    assert np.sign(np.sin(yaw)) == -np.sign(s.target.center[1])


def test_clutter_off_keeps_the_lots_and_on_moves_neighbours_and_blocks_the_aisle():
    on = SimConfig(misparked_prob=1.0, aisle_obstacle_prob=1.0)
    moved = aisle = 0
    for seed in range(6):
        for kind in ("A", "B", "C"):
            plain = generate_scene(seed, kind, SimConfig())
            # probability 0 draws nothing from the lot's own stream: the very same lot
            assert generate_scene(seed, kind, SimConfig(misparked_prob=0.0, aisle_obstacle_prob=0.0)) == plain
            cl = generate_scene(seed, kind, on)
            assert cl.target == plain.target and cl.slots == plain.slots
            t = cl.target
            mouth = t.to_slot_frame(np.asarray(t.center))[0] + t.depth / 2  # slot-frame x of the slot's mouth
            for b in cl.obstacles:
                if b.kind == "car_body":
                    x, y = t.to_slot_frame(np.asarray(b.center))
                    if abs(abs(y) - t.width) < 0.6 * t.width:  # a neighbour slot's car
                        # a car over the line reaches out past the row's slot mouths
                        front = x + b.length / 2
                        moved += front > mouth + 0.2
            obstacles = [b for b in cl.obstacles if b.kind == "obstacle"]
            plain_obstacles = [b for b in plain.obstacles if b.kind == "obstacle"]
            in_aisle = [b for b in obstacles if t.to_slot_frame(np.asarray(b.center))[0] > mouth]
            if kind == "A":
                assert not in_aisle  # scene A keeps nothing beside the target
            else:
                aisle += len(in_aisle) >= 1 and len(obstacles) > len(plain_obstacles)
            # the clutter overlaps no other object (the renderer's depth order relies on it)
            for c in in_aisle:
                assert not any(rects_overlap(c, b) for b in cl.obstacles if b is not c and b.kind != "wall")
    assert moved >= 6
    assert aisle >= 8
    # the generator's expert plans around the clutter: a collision-free maneuver in a cluttered lot
    from jparking.sim.generate import TaskSpec, plan_task
    from jparking.sim.vehicle import collisions

    lot, _, man, frames, _ = plan_task(TaskSpec("train", 1, "B", 0, ""), on)
    assert any(b.kind == "obstacle" for b in lot.obstacles)
    assert not collisions(lot, man.sample(0.05), on).any()


def test_leaning_rows_off_keep_the_lots_and_on_turn_every_slot_of_a_row_alike():
    lean_max = 20.0
    on = SimConfig(slot_lean_deg=lean_max)
    leans = []
    for seed in range(5):
        for kind, lot_kind in (("A", "ground"), ("B", "underground"), ("C", "ground"), ("C", "underground")):
            plain = generate_scene(seed, kind, SimConfig(), kind=lot_kind)
            assert generate_scene(seed, kind, SimConfig(slot_lean_deg=0.0), kind=lot_kind) == plain
            s = generate_scene(seed, kind, on, kind=lot_kind)
            assert s.target_index == plain.target_index and s.feature == plain.feature
            by_row = {row: [sl for sl in s.slots if sl.row == row] for row in (1, -1)}
            # each row turned from perpendicular by one angle, the two rows mirror images
            lean = {row: [sl.yaw - (-np.pi / 2 if row == 1 else np.pi / 2) for sl in slots]
                    for row, slots in by_row.items() if slots}
            for row, angles in lean.items():
                assert np.ptp(angles) < 1e-12
                assert abs(angles[0]) <= np.radians(lean_max) + 1e-12
            if len(lean) == 2:
                assert lean[1][0] == pytest.approx(-lean[-1][0], abs=1e-12)
            leans.append(lean[s.target.row][0])
            for row, slots in by_row.items():
                for sl in slots:
                    # the corner nearest the aisle lies on its edge, the rest of the slot behind it
                    near = np.min(np.abs(sl.corners[:, 1]))
                    assert near == pytest.approx(s.aisle_width / 2, abs=1e-9)
                    assert np.all(np.sign(sl.corners[:, 1]) == row)
                # neighbours in a row do not overlap (shrunk by 1 mm: they share their side lines)
                for a, b in zip(slots, slots[1:]):
                    shrink = [Box(q.center, q.yaw, q.depth - 1e-3, q.width - 1e-3, 1.0, 0.0, (0, 0, 0), "x")
                              for q in (a, b)]
                    assert not rects_overlap(*shrink)
            mains = [b for b in s.obstacles if b.kind not in ("car_cabin", "wheels", "wall")]
            for i, a in enumerate(mains):
                assert not any(rects_overlap(a, b) for b in mains[i + 1:]), (seed, kind, a.kind)
            # a parked car stands along its slot's axis
            for b in s.obstacles:
                if b.kind == "car_body":
                    slot = min(s.slots, key=lambda sl: np.hypot(*(np.asarray(sl.center) - b.center)))
                    turn = (b.yaw - slot.yaw + np.pi / 2) % np.pi - np.pi / 2  # nose in or out
                    assert abs(turn) < np.radians(10)
    # the angles spread over the range, both ways
    assert min(leans) < -np.radians(5) and max(leans) > np.radians(5)


def test_lean_out_of_range_is_a_config_error():
    from jparking.config import ConfigError

    with pytest.raises(ConfigError, match="slot_lean_deg"):
        SimConfig(slot_lean_deg=45.0)


def test_the_expert_parks_in_a_leaning_row():
    from jparking.sim.generate import TaskSpec, plan_task
    from jparking.sim.vehicle import collisions

    on = SimConfig(slot_lean_deg=20.0)
    for index, kind in enumerate("ABC"):
        lot, _, man, frames, _ = plan_task(TaskSpec("train", index, kind, 0, ""), on)
        goal = lot.target_pose(on)
        np.testing.assert_allclose(frames[-1], goal, atol=1e-6)
        assert not collisions(lot, man.sample(0.05), on).any()
