"""The kinematic bicycle of jparking.sim.car: limits, lag, exact arcs and odometry."""

import math

import numpy as np
import pytest

from jparking.config import SimConfig
from jparking.geometry import wrap_angle
from jparking.sim.car import Car, Command, arc_step

CFG = SimConfig()


def test_acceleration_and_brake_limits():
    car = Car(CFG, (0.0, 0.0, 0.0))
    for _ in range(10):  # 0.5 s of full throttle in reverse
        car.step(Command(accel=100.0, gear=-1, steer_rate=0.0))
    assert car.v == pytest.approx(-CFG.max_accel * 0.5)
    assert car.x < 0 and car.y == pytest.approx(0.0)
    for _ in range(40):  # the brake stops the car and never drives it forward
        car.step(Command(accel=-100.0, gear=-1, steer_rate=0.0))
    assert car.v == 0.0
    x_stopped = car.x
    car.step(Command(accel=-100.0, gear=-1, steer_rate=0.0))
    assert car.x == x_stopped


def test_gear_changes_only_at_standstill():
    car = Car(CFG, (0.0, 0.0, 0.0), speed=1.0)
    car.step(Command(accel=1.0, gear=-1, steer_rate=0.0))  # asks for reverse while rolling forward
    assert car.v == pytest.approx(1.0 - CFG.max_brake * CFG.dt)
    while car.v > 0:
        car.step(Command(accel=1.0, gear=-1, steer_rate=0.0))
    car.step(Command(accel=1.0, gear=-1, steer_rate=0.0))
    assert car.v < 0


def test_steering_rate_limit_range_and_lag():
    car = Car(CFG, (0.0, 0.0, 0.0))
    car.step(Command(accel=0.0, gear=1, steer_rate=100.0))
    assert car.steer_actuator == pytest.approx(math.radians(CFG.max_steer_rate_deg) * CFG.dt)
    assert 0 < car.steer < car.steer_actuator  # the wheels lag the actuator
    for _ in range(100):
        car.step(Command(accel=0.0, gear=1, steer_rate=100.0))
    assert car.steer_actuator == pytest.approx(math.radians(CFG.max_steer_deg))
    assert car.steer == pytest.approx(math.radians(CFG.max_steer_deg), rel=1e-3)


def test_constant_steer_drives_the_exact_circle_and_odometry_matches():
    delta = math.radians(20.0)
    start = (5.0, -2.0, 0.7)
    car = Car(CFG, start, speed=-1.0, steer=delta)
    radius = CFG.wheelbase / math.tan(delta)
    centre = np.array(start[:2]) + radius * np.array([-math.sin(start[2]), math.cos(start[2])])
    for _ in range(200):
        car.step(Command(accel=0.0, gear=-1, steer_rate=0.0))
        assert np.linalg.norm(car.pose[:2] - centre) == pytest.approx(radius, abs=1e-9)
    # Reversing 10 m on a left-steered circle turns the heading clockwise by 10 m / radius.
    assert wrap_angle(car.yaw - start[2]) == pytest.approx(wrap_angle(-10.0 / radius), abs=1e-9)
    c, s = math.cos(start[2]), math.sin(start[2])
    dx, dy = car.x - start[0], car.y - start[1]
    np.testing.assert_allclose(car.odometry, [c * dx + s * dy, -s * dx + c * dy, wrap_angle(car.yaw - start[2])],
                               atol=1e-9)


def test_arc_step_straight_and_curved_agree_in_the_limit():
    a = arc_step(1.0, 2.0, 0.3, -0.5, 0.0)
    b = arc_step(1.0, 2.0, 0.3, -0.5, 1e-7)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a == pytest.approx((1.0 - 0.5 * math.cos(0.3), 2.0 - 0.5 * math.sin(0.3), 0.3))
