"""Planners for closed-loop episodes, behind one interface.

A planner gets a batch of `Observation`s (one per episode that re-plans now) and returns, per
observation, a `Plan` in the ego frame of that moment, or None to keep driving the previous
plan. The controller then tracks it with odometry until the next re-plan (docs/design.md §7).

- `ModelPlanner`: the jparking network, from freshly rendered images and the target point
  (all episodes of a batch in one jitted call, padded to a fixed batch so it compiles once);
  each plan ends where it passes closest to the target (`eval.clip_plan_at_target`).
- `ExpertPlanner`: the oracle upper bound; it sees the scene and re-plans with the simulator's
  expert (`plan_reverse_in`) from the car's current world pose.
- `LabelPlanner`: the oracle's path as a training label would hold it, driven as the network's
  plans are: what a network that predicted its labels exactly would park (docs/metrics.md,
  "What the plan's form costs: the label planner"). Sees the scene, like the expert.
- `StraightLinePlanner`: plans one straight reverse line at the start and keeps it (a planner
  that cannot park, for tests).

Only the expert and the label planner may read `Observation.scene` / `Observation.pose`; the
model sees what a real car would: images, camera matrices and the target in its own frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np

from jparking.config import Config, EvalConfig, SimConfig
from jparking.errors import UserError
from jparking.geometry import MIRRORED_CAMERAS, camera_matrices, load_camera_config, mirror_rig, wrap_angle
from jparking.sim.controller import path_directions
from jparking.sim.expert import expert_sim_config


@dataclass(frozen=True)
class Observation:
    """What one episode shows its planner at a re-plan.

    time_s: seconds since the episode started. target_ego: (2,) the target slot's parked
    rear-axle (x, y) in the current ego frame (metres). images: (4, h, w, 3) uint8 renders of
    front, left, right, rear, or None for planners that do not look. scene / pose: the world and
    the car's world rear-axle pose (x, y, yaw) — for the oracle only.
    """

    time_s: float
    target_ego: np.ndarray
    images: np.ndarray | None
    scene: Any
    pose: np.ndarray
    target_yaw_ego: float = 0.0  # the parked heading in the current ego frame (rad)


@dataclass(frozen=True)
class Plan:
    """A path in the ego frame of its plan time: xy (M, 2) metres, yaw (M,) the car's heading
    at each point (rad; None: reverse throughout, or as read from the path when
    `read_directions`). raw_xy: the model's de-tokenized points before smoothing (K, 2), for
    plots."""

    xy: np.ndarray
    yaw: np.ndarray | None = None
    raw_xy: np.ndarray | None = None
    read_directions: bool = False  # with yaw None: directions read from the path (`path_directions`)


class Planner(Protocol):
    name: str
    needs_images: bool

    def plan(self, observations: Sequence[Observation]) -> list[Plan | None]:
        ...


def world_path_to_ego(pose_xyyaw: np.ndarray, path_xyyaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses (M, 3) -> (xy (M, 2), yaw (M,)) in the frame of an ego at `pose_xyyaw`."""
    x0, y0, a0 = pose_xyyaw
    c, s = math.cos(a0), math.sin(a0)
    d = path_xyyaw[:, :2] - (x0, y0)
    xy = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    return xy, wrap_angle(path_xyyaw[:, 2] - a0)


class ExpertPlanner:
    """Oracle: the simulator's reverse-in planner from the car's current world pose, re-run at
    every re-plan, with a reserve on the steering limit (`expert_sim_config`). When it finds no
    path from where the car is, the previous plan is kept."""

    name = "expert"
    needs_images = False

    def __init__(self, sim_cfg: SimConfig):
        self.sim_cfg = expert_sim_config(sim_cfg)

    def plan(self, observations: Sequence[Observation]) -> list[Plan | None]:
        from jparking.sim.expert import plan_reverse_in

        plans: list[Plan | None] = []
        for obs in observations:
            path = plan_reverse_in(obs.scene, np.asarray(obs.pose, np.float64), self.sim_cfg, rng=None)
            if path is None or len(path) < 2:
                plans.append(None)
                continue
            xy, yaw = world_path_to_ego(obs.pose, np.asarray(path, np.float64))
            plans.append(Plan(xy, yaw))
        return plans


class LabelPlanner:
    """The oracle's path (`plan_maneuver` from the car's world pose, `expert_sim_config`) put
    into the form of a training sample's label and driven as `ModelPlanner` drives the
    network's output: its poses every `traj_downsample_stride` frames (`sim.expert_speed /
    sim.record_hz` metres apart) from the car, `data.num_points` of them, the last on the parked
    pose when the path ends sooner (the reader's waypoints); through the token sequence and back
    (`tokens.make_sequence`, `sequence_to_points`); the one Bézier curve through them and
    `model_plan` (clipped at the target, bent, driven in reverse as `eval` says). What it loses
    against `ExpertPlanner` is what the plan's form costs; when no path exists the previous
    plan is kept, as the expert's is."""

    name = "labels"
    needs_images = False

    def __init__(self, cfg: Config):
        from jparking.models.parking_model import bezier_basis
        from jparking.sim.expert import min_turning_radius

        self.cfg = cfg
        self.sim_cfg = expert_sim_config(cfg.sim)
        self.spacing = cfg.data.traj_downsample_stride * cfg.sim.expert_speed / cfg.sim.record_hz
        self.basis = bezier_basis(cfg.data.num_points).astype(np.float64)
        self.max_curvature = 1.0 / min_turning_radius(cfg.sim)

    def label_points(self, scene, pose: np.ndarray) -> np.ndarray | None:
        """(k, 2) ego-frame waypoints of the oracle's path from world `pose`, as the token
        sequence holds them; None when the oracle finds no path."""
        from jparking import tokens
        from jparking.sim.expert import plan_maneuver

        man = plan_maneuver(scene, np.asarray(pose, np.float64), self.sim_cfg)
        if man is None:
            return None
        d = self.cfg.data
        s = self.spacing * (1 + np.arange(d.num_points))
        reach = np.nonzero(s >= man.length - 1e-9)[0]  # as the reader: up to the first on the parked pose
        num_valid = int(reach[0]) + 1 if reach.size else d.num_points
        poses = np.asarray(man.poses(np.minimum(s, man.length)), np.float64)
        xy, _ = world_path_to_ego(np.asarray(pose, np.float64), poses)
        points = np.concatenate([xy[:num_valid], np.repeat(xy[num_valid - 1:num_valid], d.num_points - num_valid, 0)])
        seq = tokens.make_sequence(np.clip(points, -d.xy_max, d.xy_max), num_valid, token_nums=d.token_nums,
                                   xy_max=d.xy_max, item_number=2)
        raw, _ = tokens.sequence_to_points(seq, token_nums=d.token_nums, xy_max=d.xy_max)
        return np.asarray(raw, np.float64)

    def plan(self, observations: Sequence[Observation]) -> list[Plan | None]:
        plans: list[Plan | None] = []
        for obs in observations:
            raw = self.label_points(obs.scene, obs.pose)
            if raw is None:
                plans.append(None)
                continue
            padded = np.concatenate([raw, np.repeat(raw[-1:], self.cfg.data.num_points - len(raw), 0)])
            smooth = self.basis[len(raw)] @ padded
            plans.append(model_plan(raw, smooth, np.asarray(obs.target_ego, np.float64), self.cfg.eval,
                                    self.max_curvature))
        return plans


class StraightLinePlanner:
    """Plans `length` metres of straight reversing at the episode's start, then keeps that plan:
    it never turns into a slot (the test of a planner that cannot park)."""

    name = "straight"
    needs_images = False

    def __init__(self, length: float = 4.0, step: float = 0.1):
        self.length, self.step = length, step

    def plan(self, observations: Sequence[Observation]) -> list[Plan | None]:
        n = int(round(self.length / self.step)) + 1
        line = np.stack([-np.linspace(0.0, self.length, n), np.zeros(n)], axis=1)
        return [Plan(line, np.zeros(n)) if obs.time_s == 0.0 else None for obs in observations]


class ModelPlanner:
    """The jparking network: `make_plan_fn(cfg)` jitted, on the rendered surround view and the
    target in the ego frame. Batches are padded to `batch_size` rows (repeating the last) so
    the function compiles once; the plan is the Bézier-smoothed points with the ego origin
    prepended (the model predicts future points only), driven in reverse throughout
    (`eval.plan_directions` "reverse": the reference's data has reversing segments only). With
    "path" the directions are read from the path (`controller.path_directions`), and a plan
    whose de-tokenized points turn back (a cusp, which one Bézier curve through all points
    would round off) is driven on those points themselves. With `eval.mirror_average` each plan
    is the mean of the plan of the view and the mirror image of the plan of its mirror image
    (docs/design.md §7)."""

    name = "model"
    needs_images = True

    def __init__(self, cfg: Config, variables, batch_size: int = 1):
        import jax

        from jparking.models import make_plan_fn
        from jparking.sim.expert import min_turning_radius

        self.cfg = cfg
        self.batch_size = max(int(batch_size), 1)
        self._plan = make_plan_fn(cfg, beam_width=cfg.eval.beam_width, beam_length_alpha=cfg.eval.beam_length_alpha)
        self.variables = jax.tree_util.tree_map(jax.numpy.asarray, variables)
        # the rig the network is told: the calibration, which is the rendered rig unless given
        told = cfg.eval.calibration or cfg.sim.camera_config
        intr, extr, _ = camera_matrices(load_camera_config(told), cfg.data.image_size)
        self.intrinsics = intr.astype(np.float32)
        self.extrinsics = extr.astype(np.float32)
        self.max_curvature = 1.0 / min_turning_radius(cfg.sim)  # the car's tightest curvature (1/m)
        self.mirrored = mirror_rig(self.intrinsics, self.extrinsics, cfg.data.image_size[1])

    def plan_arrays(self, images: np.ndarray, target: np.ndarray, intrinsics: np.ndarray | None = None,
                    extrinsics: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Run the network on resized images (B, 4, H, W, 3) (uint8, or float32 normalised) and targets (B, 2)
        (camera matrices (B, 4, 3, 3) / (B, 4, 4, 4): the simulated rig's unless given);
        returns numpy raw_points, num_valid, points, headings with B rows."""
        b = images.shape[0]
        if intrinsics is None:
            intrinsics = np.broadcast_to(self.intrinsics, (b, *self.intrinsics.shape))
        if extrinsics is None:
            extrinsics = np.broadcast_to(self.extrinsics, (b, *self.extrinsics.shape))
        out = {k: [] for k in ("raw_points", "num_valid", "points", "headings")}
        for start in range(0, b, self.batch_size):
            rows = [np.asarray(images[start:start + self.batch_size])] + [
                np.asarray(a[start:start + self.batch_size], np.float32) for a in (intrinsics, extrinsics, target)]
            real = rows[0].shape[0]
            if real < self.batch_size:  # pad to the compiled batch by repeating the last row
                rows = [np.concatenate([a, np.repeat(a[-1:], self.batch_size - real, 0)]) for a in rows]
            res = self._plan(self.variables, *rows)
            for key in out:
                out[key].append(np.asarray(getattr(res, key))[:real])
        return {k: np.concatenate(v) for k, v in out.items()}

    def plan(self, observations: Sequence[Observation]) -> list[Plan | None]:
        from jparking.data.transforms import resize_images

        if not observations:
            return []
        images = np.stack([resize_images(o.images, self.cfg.data) for o in observations])
        from jparking.models.parking_model import model_target

        point = np.stack([np.asarray(o.target_ego, np.float32) for o in observations])
        yaw = np.array([o.target_yaw_ego for o in observations], np.float32)
        if not self.cfg.eval.mirror_average:
            res = self.plan_arrays(images, model_target(self.cfg, {"target": point, "target_yaw": yaw}))
            return [self._plan_of(res, i, observations[i]) for i in range(len(observations))]
        # the view and its mirror image in one batch: rows [0, b) as seen, [b, 2b) mirrored
        b = len(observations)
        flip = np.array([1.0, -1.0], np.float32)
        both_images = np.concatenate([images, images[:, list(MIRRORED_CAMERAS), :, ::-1]])
        both_target = model_target(self.cfg, {"target": np.concatenate([point, point * flip]),
                                              "target_yaw": np.concatenate([yaw, -yaw])})
        intr = np.concatenate([np.broadcast_to(m, (b, *m.shape)) for m in (self.intrinsics, self.mirrored[0])])
        extr = np.concatenate([np.broadcast_to(m, (b, *m.shape)) for m in (self.extrinsics, self.mirrored[1])])
        res = self.plan_arrays(both_images, both_target, intr, extr)
        return [self._plan_of(res, i, observations[i], mirror_row=b + i) for i in range(b)]

    def _plan_of(self, res: dict[str, np.ndarray], i: int, observation: Observation,
                 mirror_row: int | None = None) -> Plan:
        """The plan of row i of `plan_arrays`' output; with `mirror_row`, the mean of row i's
        points and the mirror image (y -> −y) of that row's: the smoothed points index by
        index (both curves sampled at the same parameters), the raw points over the first
        min(n_i, n_mirror) of them."""
        n = int(res["num_valid"][i])
        raw = np.asarray(res["raw_points"][i][:n], np.float64)
        smooth = np.asarray(res["points"][i], np.float64)
        if mirror_row is not None:
            n = min(n, int(res["num_valid"][mirror_row]))
            flip = np.array([1.0, -1.0])
            raw = 0.5 * (raw[:n] + np.asarray(res["raw_points"][mirror_row][:n], np.float64) * flip)
            smooth = 0.5 * (smooth + np.asarray(res["points"][mirror_row], np.float64) * flip)
        if n == 0:  # no waypoint: stay where we are
            return Plan(np.zeros((1, 2)), None, np.zeros((0, 2)))
        return model_plan(raw, smooth, np.asarray(observation.target_ego, np.float64), self.cfg.eval,
                          self.max_curvature)


def model_plan(raw: np.ndarray, smooth: np.ndarray, target_ego: np.ndarray, eval_cfg: EvalConfig,
               max_curvature: float = 0.0) -> Plan:
    """The plan driven from the network's de-tokenized points `raw` (K, 2) and their Bézier
    smoothing `smooth` (P, 2), both in the ego frame: the ego origin prepended, ended where it
    passes closest to `target_ego` (`eval.clip_plan_at_target`), then bent onto the target
    (`eval.bend_plan_to_target` × `max_curvature`, the car's tightest curvature, 1/m; see
    `bend_to_point`). With `eval.plan_directions` "path", a plan whose (clipped) raw points turn
    back is driven on those points, its directions read from them (`ModelPlanner`)."""
    origin = np.zeros((1, 2))
    clip = (lambda xy: clip_at_closest_approach(xy, target_ego)) if eval_cfg.clip_plan_at_target else (lambda xy: xy)
    xy = clip(np.concatenate([origin, smooth]))
    read = eval_cfg.plan_directions == "path"
    if read:
        points = clip(np.concatenate([origin, raw]))
        if len(points) > 2 and np.any(np.diff(path_directions(points)) != 0):
            xy = points
    if eval_cfg.bend_plan_to_target > 0:
        xy = bend_to_point(xy, target_ego, eval_cfg.bend_plan_to_target * max_curvature)
    return Plan(xy, None, raw, read)


def bend_to_point(xy: np.ndarray, point: np.ndarray, max_added_curvature: float) -> np.ndarray:
    """The polyline xy (M, 2), bent so that its end moves onto `point` (2,): each point moves
    by w(u)·c, with c = point − xy[−1], u its arc length over the whole length L, and
    w(u) = 3u² − 2u³, so the start and both end headings stay as they were. The bend adds at
    most 6|c|/L² of curvature (the largest |w''| is 6); where that would exceed
    `max_added_curvature` (1/m), c is shortened to keep within it, and the end moves only part of
    the way (a short plan cannot move the car sideways)."""
    xy = np.asarray(xy, np.float64)
    if len(xy) < 2:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    length = s[-1]
    c = np.asarray(point, np.float64) - xy[-1]
    gap = float(np.linalg.norm(c))
    if length < 1e-6 or gap < 1e-9:
        return xy
    c = c * min(1.0, max_added_curvature * length * length / (6.0 * gap))
    u = s / length
    return xy + (u * u * (3.0 - 2.0 * u))[:, None] * c


def clip_at_closest_approach(xy: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The polyline xy (M, 2) up to where it passes closest to `point` (2,), ending exactly at
    that closest point (the first one on a tie); one point when that is the start."""
    xy = np.asarray(xy, np.float64)
    if len(xy) < 2:
        return xy
    a, d = xy[:-1], np.diff(xy, axis=0)
    dd = np.einsum("ij,ij->i", d, d)
    s = np.clip(np.einsum("ij,ij->i", point - a, d) / np.maximum(dd, 1e-12), 0.0, 1.0)
    q = a + s[:, None] * d
    k = int(np.argmin(np.linalg.norm(q - point, axis=1)))
    if k == 0 and s[0] == 0.0:
        return xy[:1]
    return np.concatenate([xy[:k + 1], q[k:k + 1]])


PLANNERS = ("model", "expert", "labels")


def make_planner(kind: str, cfg: Config, variables=None, batch_size: int = 1) -> Planner:
    """Build a planner by name: "model" (needs `variables`), "expert" or "labels"."""
    if kind == "model":
        if variables is None:
            raise UserError("--planner model needs trained variables (give --workdir)")
        return ModelPlanner(cfg, variables, batch_size)
    if kind == "expert":
        return ExpertPlanner(cfg.sim)
    if kind == "labels":
        return LabelPlanner(cfg)
    raise UserError(f"planner = {kind!r}: expected one of {list(PLANNERS)}")
