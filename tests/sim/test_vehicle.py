import numpy as np

from jparking.config import SimConfig
from jparking.sim.scene import Box, generate_scene
from jparking.sim.vehicle import collides, collisions, footprint


def test_footprint_geometry():
    cfg = SimConfig()
    fp = footprint(1.0, 2.0, np.pi / 2, cfg)
    # heading +y: the rear bumper is rear_overhang behind the axle, the front length - overhang ahead
    assert np.isclose(fp[:, 1].min(), 2.0 - cfg.rear_overhang)
    assert np.isclose(fp[:, 1].max(), 2.0 + cfg.length - cfg.rear_overhang)
    assert np.isclose(fp[:, 0].max() - fp[:, 0].min(), cfg.width)


def test_collides_with_boxes_and_walls():
    cfg = SimConfig()
    s = generate_scene(0, "A", cfg)
    s.obstacles = [Box((5.0, 0.0), 0.3, 1.0, 1.0, 1.0, 0.0, (1, 0, 0), "obstacle"),
                   Box((0.0, -4.0), 0.0, 20.0, 0.3, 3.0, 0.0, (1, 1, 1), "wall")]
    assert collides(s, 3.0, 0.0, 0.0, cfg)  # the front reaches x = 6.7
    assert not collides(s, -3.0, 0.0, 0.0, cfg)
    assert collides(s, -3.0, -3.0, 0.0, cfg)  # the right side at y = -3.95 touches the wall
    assert not collides(s, -3.0, -2.8, 0.0, cfg)
    # rotated: heading -x from x = 3.0 reaches x = 3 - 3.7 = -0.7, away from the box
    assert not collides(s, 3.0, 0.0, np.pi, cfg)
    got = collisions(s, np.array([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]), cfg)
    assert got.tolist() == [True, False]
    # a margin grows the car
    assert collides(s, -3.0, -2.8, 0.0, cfg, margin=0.2)


def test_boxes_above_the_car_are_not_obstacles():
    cfg = SimConfig()
    s = generate_scene(0, "A", cfg)
    s.obstacles = [Box((0.0, 0.0), 0.0, 3.0, 3.0, 0.5, 2.5, (1, 1, 1), "obstacle")]
    assert not collides(s, 0.0, 0.0, 0.0, cfg)
