import json

import numpy as np
import pytest

from jparking.config import SimConfig
from jparking.sim.scene import Scene, generate_scene, rects_overlap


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
