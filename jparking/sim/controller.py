"""Path-tracking controller of docs/design.md §7 (paper §III-C), numpy only.

A plan is a path in the ego frame of the moment it was made (t0). Between plans the controller
locates the car on it from the change of the car's odometry since t0, so no global pose is used.

Lateral: rear-wheel feedback (RWF; Samson's law as in Paden et al. 2016, §V-B2) on the rear
axle. For a car moving forward at v > 0 along a path of curvature κ, with heading error
θe = yaw − path tangent and lateral error e (positive left of the path),

    ω = v·κ·cos θe / (1 − κ·e) − k_θ·|v|·θe − k_e·v·(sin θe / θe)·e,    δ_ref = atan(L·ω / v).

Reversing is the same law applied to a "mirrored" car facing the direction of travel: its
heading is yaw + π, its speed −v > 0 and its steering −δ (the rear axle's kinematics
ψ̇ = v·tan δ / L are unchanged by that substitution), so δ_ref(reverse) = −δ_ref(mirrored).
Because ω is proportional to the speed, δ_ref does not depend on it, which keeps the law defined
at standstill.

Cascade PID: the speed loop turns the error between a speed profile and the measured speed into
throttle/brake (plus the profile's own deceleration as feed-forward), and the steering loop turns
the error between δ_ref and the measured wheel angle into a steering-rate command. The speed
profile is target_speed, limited near the path's end to √(2·STOP_DECEL·distance left) so the car
brakes to a stop on the end point; at or past the end it brakes fully and holds. From
standstill it first turns the wheels to δ_ref (STEER_BEFORE_GO).

Paths with cusps are driven segment by segment, stopping at each cusp. A cusp is read from the
path's yaw against its tangent; a path without yaw is driven in reverse throughout, or, when
asked (`path_directions`), in the direction its first step takes from the car, turning back
wherever the path does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jparking.config import EvalConfig, SimConfig
from jparking.geometry import wrap_angle
from jparking.sim.car import Command

# Deceleration of the stopping profile at the path's end (m/s²), well inside the brake's limit.
STOP_DECEL = 0.8
# Resampling step of a plan before tracking (m), and the half-window of the curvature smoother.
RESAMPLE_STEP = 0.05
CURVATURE_SMOOTH = 5
# Curvature feed-forward preview (m): window and how far ahead of the car it is centred.
PREVIEW_WINDOW = 1.0
PREVIEW_AHEAD = 0.15
# Below this distance to a segment's end (m) a stopped car has reached it.
END_TOLERANCE = 0.05
# Steps of a path without yaw shorter than this (m) do not set a direction (`path_directions`):
# token noise on the short plans near the goal must not read as a turn back.
DIRECTION_MIN_STEP = 0.05
# A car slower than this (m/s) counts as stopped.
STOPPED_SPEED = 0.05
# From standstill the car waits until its wheels are within this angle (rad) of δ_ref, as a
# driver turns the wheel before moving off: the rate-limited steering would otherwise lag the
# start of a curved plan.
STEER_BEFORE_GO = math.radians(3.0)


@dataclass(frozen=True)
class Segment:
    """One direction's stretch of a plan, resampled: xy (K, 2) plan-frame metres, tangent (K,)
    direction of travel (rad), curvature (K,) dθ/ds (1/m) and its preview average (the
    feed-forward), s (K,) arc length, direction ±1."""

    xy: np.ndarray
    tangent: np.ndarray
    curvature: np.ndarray
    preview: np.ndarray
    s: np.ndarray
    direction: int


def _segment(xy: np.ndarray, direction: int, yaw: np.ndarray | None = None) -> Segment:
    d = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d)])
    n = max(int(math.ceil(s[-1] / RESAMPLE_STEP)), 1) + 1
    s_new = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(s_new, s, xy[:, 0]), np.interp(s_new, s, xy[:, 1])], axis=1)
    if yaw is not None:  # the planner's headings: exact tangents (+π when reversing)
        tangent = np.interp(s_new, s, np.unwrap(yaw)) + (0.0 if direction > 0 else math.pi)
    elif n >= 3:
        g = np.gradient(pts, s_new, axis=0, edge_order=2)
        tangent = np.unwrap(np.arctan2(g[:, 1], g[:, 0]))
    else:
        g = xy[-1] - xy[0]
        tangent = np.full(n, math.atan2(g[1], g[0]))
    kappa = np.gradient(tangent, s_new, edge_order=2) if n >= 3 else np.zeros(n)
    if yaw is None and n >= 3:
        w = min(CURVATURE_SMOOTH, (n - 1) // 2)
        if w > 0:  # moving average: the finite differences of a token path are noisy
            kappa = np.convolve(np.pad(kappa, w, mode="edge"), np.ones(2 * w + 1) / (2 * w + 1), mode="valid")
    return Segment(pts, tangent, kappa, _preview(kappa), s_new, direction)


def _preview(kappa: np.ndarray) -> np.ndarray:
    """Curvature averaged over PREVIEW_WINDOW metres centred PREVIEW_AHEAD ahead (ends padded
    with their values): the steering is rate-limited, so it must start turning before a
    curvature step to straddle it instead of lagging behind it."""
    half = int(round(PREVIEW_WINDOW / 2 / RESAMPLE_STEP))
    ahead = int(round(PREVIEW_AHEAD / RESAMPLE_STEP))
    padded = np.pad(kappa, (half, half + ahead), mode="edge")
    c = np.concatenate([[0.0], np.cumsum(padded)])
    width = 2 * half + 1
    return (c[ahead + width:] - c[ahead:-width])[:len(kappa)] / width


def path_directions(xy: np.ndarray, default_direction: int = -1, min_step: float = DIRECTION_MIN_STEP) -> np.ndarray:
    """(M − 1,) ±1: the direction of each step of a path without yaw that starts at the car, in
    the car's frame (heading +x). The first step of at least `min_step` metres drives forward
    (+1) when it moves along +x, else in reverse; after it the direction flips wherever a step
    of at least `min_step` turns back on the previous one (by more than 90°: a cusp). Shorter
    steps keep the direction before them; with no step that long, `default_direction`."""
    step = np.diff(np.asarray(xy, np.float64), axis=0)
    big = np.nonzero(np.linalg.norm(step, axis=1) >= min_step)[0]
    if big.size == 0:
        return np.full(len(step), default_direction, np.int64)
    first = 1 if step[big[0], 0] > 0 else -1
    s = step[big]
    flips = np.concatenate([[0], np.cumsum(np.einsum("ij,ij->i", s[1:], s[:-1]) < 0)])
    at_big = first * (1 - 2 * (flips % 2))
    # every step takes the direction of the last long step at or before it (the first long one before it)
    owner = np.maximum(np.searchsorted(big, np.arange(len(step)), side="right") - 1, 0)
    return at_big[owner]


def split_path(xy: np.ndarray, yaw: np.ndarray | None = None, default_direction: int = -1,
               read_directions: bool = False) -> list[Segment]:
    """Split a plan into same-direction segments and resample them.

    xy (M, 2) plan-frame metres; yaw (M,) the car's heading at each point (None: every step
    drives in `default_direction`, or with `read_directions` as `path_directions` reads them
    from the path). A step's direction is +1 when it moves along the car's heading, −1 against
    it. Steps shorter than 1 mm are dropped; fewer than two distinct points give no segment.
    """
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[-1] != 2:
        raise ValueError(f"expected a path of shape (M, 2), got {xy.shape}")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) >= 1e-3])
    xy = xy[keep]
    yaw = None if yaw is None else np.asarray(yaw, np.float64)[keep]
    if len(xy) < 2:
        return []
    step = np.diff(xy, axis=0)
    if yaw is None:
        dirs = path_directions(xy, default_direction) if read_directions else np.full(len(step), default_direction)
    else:
        heading = yaw[:-1] + 0.5 * wrap_angle(yaw[1:] - yaw[:-1])  # the step's mean heading
        along = step[:, 0] * np.cos(heading) + step[:, 1] * np.sin(heading)
        dirs = np.where(along >= 0, 1, -1)
    segments, start = [], 0
    for k in range(1, len(dirs) + 1):
        if k == len(dirs) or dirs[k] != dirs[start]:
            seg_yaw = None if yaw is None else yaw[start:k + 1]
            segments.append(_segment(xy[start:k + 1], int(dirs[start]), seg_yaw))
            start = k
    return segments


def relative_pose(origin_xyyaw: np.ndarray, pose_xyyaw: np.ndarray) -> np.ndarray:
    """`pose` expressed in the frame of `origin` (both (x, y, yaw) in one common frame)."""
    x0, y0, a0 = origin_xyyaw
    c, s = math.cos(a0), math.sin(a0)
    dx, dy = pose_xyyaw[0] - x0, pose_xyyaw[1] - y0
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(pose_xyyaw[2] - a0))])


class _PID:
    def __init__(self, kp: float, ki: float, kd: float, limit: float):
        self.kp, self.ki, self.kd, self.limit = kp, ki, kd, limit
        self.reset()

    def reset(self):
        self.integral, self.prev = 0.0, None

    def __call__(self, error: float, dt: float) -> float:
        self.integral = float(np.clip(self.integral + error * dt, -self.limit, self.limit))
        deriv = 0.0 if self.prev is None else (error - self.prev) / dt
        self.prev = error
        return self.kp * error + self.ki * self.integral + self.kd * deriv


@dataclass(frozen=True)
class Tracking:
    """The controller's view at one step: errors on the active segment (e positive left of the
    path, θe in rad), distance left on it (m), speed target (m/s), δ_ref (rad), whether the plan
    is finished (its last segment reached and the car stopped)."""

    lateral: float
    heading: float
    remaining: float
    speed_ref: float
    steer_ref: float
    finished: bool


class Controller:
    """Tracks the latest plan with RWF + cascade PID (module docstring). Gains from EvalConfig,
    car limits from SimConfig."""

    def __init__(self, eval_cfg: EvalConfig, sim_cfg: SimConfig):
        self.ecfg, self.scfg = eval_cfg, sim_cfg
        self.max_steer = math.radians(sim_cfg.max_steer_deg)
        self.speed_pid = _PID(eval_cfg.speed_kp, eval_cfg.speed_ki, eval_cfg.speed_kd, limit=2.0)
        self.steer_pid = _PID(eval_cfg.steer_kp, eval_cfg.steer_ki, eval_cfg.steer_kd, limit=1.0)
        self.segments: list[Segment] = []
        self.plan_odom = np.zeros(3)
        self.seg_index = 0
        self.proj_index = 0
        self.last = Tracking(0.0, 0.0, 0.0, 0.0, 0.0, True)

    def set_plan(self, xy: np.ndarray, yaw: np.ndarray | None, odometry: np.ndarray,
                 read_directions: bool = False) -> None:
        """A new plan: path xy (M, 2) and headings yaw (M,) (or None: reverse throughout, or
        with `read_directions` the directions `path_directions` reads) in the ego frame at the
        moment of `odometry` (the car's odometry pose then)."""
        self.segments = split_path(xy, yaw, read_directions=read_directions)
        self.plan_odom = np.asarray(odometry, np.float64).copy()
        self.seg_index = 0
        self.proj_index = 0
        self.speed_pid.reset()

    def _project(self, seg: Segment, p: np.ndarray, fresh: bool) -> int:
        """Index of the nearest resampled point, searched near the segment's start on a fresh
        segment and then in a window around the last match (so a curved path never makes the
        match jump ahead)."""
        if fresh:
            lo, hi = 0, min(int(3.0 / RESAMPLE_STEP) + 1, len(seg.s))
        else:
            lo = max(self.proj_index - int(0.5 / RESAMPLE_STEP), 0)
            hi = min(self.proj_index + int(2.0 / RESAMPLE_STEP) + 1, len(seg.s))
        d = np.linalg.norm(seg.xy[lo:hi] - p, axis=1)
        return lo + int(np.argmin(d))

    def step(self, odometry: np.ndarray, speed: float, steer: float, dt: float) -> Command:
        """One control step from the car's odometry pose, signed speed (m/s) and measured wheel
        angle (rad)."""
        if self.seg_index >= len(self.segments):
            self.last = Tracking(0.0, 0.0, 0.0, 0.0, 0.0, True)
            return Command(accel=-self.scfg.max_brake, gear=-1 if speed <= 0 else 1, steer_rate=0.0)
        pose = relative_pose(self.plan_odom, np.asarray(odometry))
        seg = self.segments[self.seg_index]
        i = self._project(seg, pose[:2], fresh=self.proj_index == 0)
        self.proj_index = max(i, 1)
        theta = seg.tangent[i]
        d = pose[:2] - seg.xy[i]
        along = math.cos(theta) * d[0] + math.sin(theta) * d[1]
        # Arc length left, negative once past the end (along the end tangent).
        remaining = float(seg.s[-1] - seg.s[i] - along)

        # Advance past a reached cusp (or finish) once stopped on it.
        if remaining < END_TOLERANCE and abs(speed) < STOPPED_SPEED:
            self.seg_index += 1
            self.proj_index = 0
            self.speed_pid.reset()
            return self.step(odometry, speed, steer, dt)

        # --- lateral: RWF on the mirrored car when reversing ---------------------------------
        e = -math.sin(theta) * d[0] + math.cos(theta) * d[1]
        heading = pose[2] if seg.direction > 0 else pose[2] + math.pi
        th_e = float(wrap_angle(heading - theta))
        kappa = float(seg.preview[i])
        sinc = 1.0 if abs(th_e) < 1e-6 else math.sin(th_e) / th_e
        omega_per_v = (kappa * math.cos(th_e) / max(1.0 - kappa * e, 0.2)
                       - self.ecfg.rwf_k_heading * th_e - self.ecfg.rwf_k_lateral * sinc * e)
        steer_ref = math.atan(self.scfg.wheelbase * omega_per_v)
        if seg.direction < 0:
            steer_ref = -steer_ref
        steer_ref = float(np.clip(steer_ref, -self.max_steer, self.max_steer))
        steer_rate = self.steer_pid(steer_ref - steer, dt)

        # --- longitudinal: stopping profile, speed PID with its feed-forward -----------------
        target = self.ecfg.target_speed
        if abs(speed) < STOPPED_SPEED and abs(steer_ref - steer) > STEER_BEFORE_GO and remaining > 0.0:
            self.speed_pid.reset()
            self.last = Tracking(e, th_e, remaining, 0.0, steer_ref, False)
            return Command(accel=-self.scfg.max_brake, gear=seg.direction, steer_rate=float(steer_rate))
        if remaining <= 0.0:
            speed_ref, accel = 0.0, -self.scfg.max_brake
            self.speed_pid.reset()
        else:
            speed_ref = min(target, math.sqrt(2.0 * STOP_DECEL * remaining))
            feed_forward = -STOP_DECEL if speed_ref < target else 0.0
            moving_wrong_way = speed * seg.direction < -STOPPED_SPEED
            measured = 0.0 if moving_wrong_way else abs(speed)
            accel = feed_forward + self.speed_pid(speed_ref - measured, dt)
        self.last = Tracking(e, th_e, remaining, speed_ref, steer_ref, False)
        return Command(accel=float(accel), gear=seg.direction, steer_rate=float(steer_rate))

    @property
    def finished(self) -> bool:
        """The plan's last segment is reached (or there is no plan)."""
        return self.seg_index >= len(self.segments)
