"""RWF + cascade PID controller on analytic paths, tracked through the car."""

import math

import numpy as np
import pytest

from jparking.config import EvalConfig, SimConfig
from jparking.geometry import wrap_angle
from jparking.sim.car import Car, arc_step
from jparking.sim.controller import DIRECTION_MIN_STEP, Controller, path_directions, relative_pose, split_path

SIM, EVAL = SimConfig(), EvalConfig()


def reverse_arc(radius=6.0, straight=2.0, turn=math.pi / 2, left=True, start=(0.0, 0.0, 0.0), step=0.1):
    """World poses (M, 3) of a car reversing straight, then on an arc, then straight."""
    poses = [tuple(start)]
    for length, kappa in ((straight, 0.0), (radius * turn, (1 if left else -1) / radius), (straight, 0.0)):
        n = int(round(length / step))
        for _ in range(n):
            poses.append(arc_step(*poses[-1], -length / n, kappa))
    return np.array(poses)


def drive(path_w, start, replan_hz=None, seconds=40.0, with_yaw=True):
    """Drive the car from `start` along world path `path_w` (M, 3); with `replan_hz`, re-send the
    path's remainder in the current ego frame at that rate (what a planner does); without
    `with_yaw` the plan is points only, its directions read from the path. Returns the car and
    the per-step distance of the rear axle from the path."""
    car, ctl = Car(SIM, start), Controller(EVAL, SIM)
    errors, next_plan = [], 0.0
    for _ in range(int(seconds / SIM.dt)):
        if replan_hz is None and next_plan == 0.0 or replan_hz and car.time >= next_plan - 1e-9:
            k = int(np.argmin(np.linalg.norm(path_w[:, :2] - car.pose[:2], axis=1)))
            ego = np.array([relative_pose(car.pose, p) for p in path_w[k:]])
            ctl.set_plan(ego[:, :2], ego[:, 2] if with_yaw else None, car.odometry, read_directions=not with_yaw)
            next_plan = car.time + (1.0 / replan_hz if replan_hz else math.inf)
        car.step(ctl.step(car.odometry, car.v, car.steer, SIM.dt))
        errors.append(np.linalg.norm(path_w[:, :2] - car.pose[:2], axis=1).min())
        if ctl.finished and car.v == 0.0:
            break
    return car, np.array(errors)


@pytest.mark.parametrize("left", [True, False])
def test_tracks_a_reverse_arc_and_stops_on_its_end(left):
    path = reverse_arc(left=left, start=(3.0, 1.0, 0.4))
    car, err = drive(path, path[0])
    assert err.max() < 0.08  # the worst is at the curvature steps of the path
    assert np.linalg.norm(car.pose[:2] - path[-1, :2]) < 0.05
    assert abs(math.degrees(car.yaw - path[-1, 2])) < 1.0
    assert car.v == 0.0
    # reversed at about the target speed
    assert car.time < (2 * 2.0 + 6.0 * math.pi / 2) / EVAL.target_speed + 5.0


def test_converges_from_an_offset_start():
    path = reverse_arc()
    car, err = drive(path, (0.0, 0.3, math.radians(5.0)))
    assert err[-1] < 0.05 and err[len(err) // 2:].max() < 0.1
    assert np.linalg.norm(car.pose[:2] - path[-1, :2]) < 0.1


def test_replanning_in_the_ego_frame_with_odometry():
    path = reverse_arc(radius=5.0, turn=math.radians(100), start=(-4.0, 2.0, -0.3))
    car, err = drive(path, path[0], replan_hz=EVAL.trajectory_pub_frequency)
    assert err.max() < 0.08
    assert np.linalg.norm(car.pose[:2] - path[-1, :2]) < 0.05


def test_path_with_a_cusp_is_driven_in_both_gears():
    fwd = [(0.0, 0.0, 0.0)]
    for _ in range(20):
        fwd.append(arc_step(*fwd[-1], 0.1, 0.0))  # 2 m forward
    back = reverse_arc(radius=6.0, turn=math.radians(60), start=fwd[-1])
    path = np.concatenate([np.array(fwd), back[1:]])
    segments = split_path(path[:, :2], path[:, 2])
    assert [s.direction for s in segments] == [1, -1]
    car, err = drive(path, path[0])
    assert err.max() < 0.1
    assert np.linalg.norm(car.pose[:2] - path[-1, :2]) < 0.05


def _pull_forward_then_reverse():
    fwd = [(0.0, 0.0, 0.0)]
    for _ in range(10):
        fwd.append(arc_step(*fwd[-1], 0.1, 1 / 6.0))  # 1 m forward, turning left
    back = reverse_arc(radius=6.0, turn=math.radians(60), left=False, start=fwd[-1])
    return np.concatenate([np.array(fwd), back[1:]]), len(fwd) - 1


def test_directions_read_from_a_path_without_yaw():
    path, cusp = _pull_forward_then_reverse()
    dirs = path_directions(path[:, :2])
    assert dirs.tolist() == [1] * cusp + [-1] * (len(path) - 1 - cusp)
    # every step reversing; a plan that starts reversing and pulls forward after 1 m
    assert path_directions(path[cusp:, :2]).tolist() == [-1] * (len(path) - 1 - cusp)
    assert path_directions(path[cusp::-1, :2]).tolist() == [-1] * cusp
    back_then_fwd = np.concatenate([path[cusp::-1, :2], path[1:cusp + 1, :2]])
    assert path_directions(back_then_fwd).tolist() == [-1] * cusp + [1] * cusp
    # steps shorter than DIRECTION_MIN_STEP set nothing: noise at the start or a wiggle at a plan's end
    tiny = 0.4 * DIRECTION_MIN_STEP
    noisy = np.array([[0.0, 0.0], [tiny, 0.0], [-0.3, 0.0], [-0.6, 0.0], [-0.6 + tiny, 0.0], [-0.9, 0.0]])
    assert path_directions(noisy).tolist() == [-1] * 5
    assert path_directions(np.array([[0.0, 0.0], [tiny, 0.0]])).tolist() == [-1]
    assert path_directions(np.array([[0.0, 0.0], [tiny, 0.0]]), default_direction=1).tolist() == [1]
    segments = split_path(path[:, :2], None, read_directions=True)
    assert [s.direction for s in segments] == [1, -1]
    assert [s.direction for s in split_path(path[:, :2], None)] == [-1]  # reverse throughout unless asked


def test_points_with_a_cusp_are_driven_in_both_gears():
    """A plan of points only (as the network gives), pulling forward 1 m before reversing: with
    its directions read from the path the car drives both legs and stops on the end."""
    path, cusp = _pull_forward_then_reverse()
    car, err = drive(path, path[0], replan_hz=EVAL.trajectory_pub_frequency, with_yaw=False)
    assert err.max() < 0.1
    assert np.linalg.norm(car.pose[:2] - path[-1, :2]) < 0.05
    assert abs(math.degrees(wrap_angle(car.yaw - path[-1, 2]))) < 2.0


def test_no_path_brakes_and_holds():
    car, ctl = Car(SIM, (0.0, 0.0, 0.0), speed=-1.0), Controller(EVAL, SIM)
    ctl.set_plan(np.zeros((1, 2)), None, car.odometry)
    for _ in range(40):
        car.step(ctl.step(car.odometry, car.v, car.steer, SIM.dt))
    assert ctl.finished and car.v == 0.0
