"""Closed-loop episodes: a planner re-plans at 1 Hz, the controller drives the car.

An episode: a held-out scene and start from its seed (`make_episodes`), the car at rest on the
start pose, and then every `SimConfig.dt`:

    at t = k / trajectory_pub_frequency: observe (render if the planner looks), plan, and hand
        the plan with the car's odometry of that moment to the controller;
    controller step -> car step;
    collision of the footprint with any obstacle or wall            -> "collision" (ends)
    stopped (|v| < STOPPED_SPEED) for hold_s                         -> classify_stop (ends)
    t >= timeout_s                                                   -> "timeout" (ends)

Outcome classes and the slot-frame errors are defined in jparking.eval.metrics and
docs/metrics.md. Episodes of one batch run in lockstep so that the model plans all of them in
one call; `run_episodes` is what each worker process runs.

Camera ablation (`EpisodeSpec.ablation`, docs/metrics.md): "blank" hands the planner black
images (every pixel 0) instead of renders; "sky" renders with `sky_camera_config`, the rig with
every camera pitched to SKY_PITCH_DEG (looking up, no ground in view); "other-lot" shows the
views of another lot of the same scene type (`other_lot_spec`) from the poses of that lot's
expert maneuver, each taken as far along it as the car has driven: real views of a parking
maneuver, as in training, that say nothing of this episode's lot. Nothing else changes: the
planner's camera matrices stay those of the nominal rig, and the scene, start, target,
odometry and controller are those of the sighted episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from jparking.config import Config
from jparking.errors import UserError
from jparking.eval.metrics import EpisodeOutcome, classify_stop
from jparking.eval.planners import Observation, Plan, Planner
from jparking.geometry import CAMERAS, load_camera_config, se2_to_ego, wrap_angle
from jparking.sim.car import Car
from jparking.sim.controller import STOPPED_SPEED, Controller
from jparking.sim.rig import render_size_for

# Driven poses are kept at this rate (Hz) for plots.
TRACE_HZ = 10.0
# Frames for the animation are rendered at this rate (Hz) and shrunk by this factor.
FRAME_HZ = 2.0
FRAME_SCALE = 0.5

# Camera ablations: "none" (the cameras as they are), "blank" (black images), "sky" (the rig
# pitched to look at the sky), "other-lot" (another lot's expert maneuver).
ABLATIONS = ("none", "blank", "sky", "other-lot")
# Pitch of every camera of the sky rig (degrees; the rig's convention: positive looks down).
SKY_PITCH_DEG = -85.0
# The other-lot ablation's lot: the drawn episode of this index offset, a lot that no evaluated
# episode of fewer episodes has.
OTHER_LOT_INDEX_OFFSET = 1_000_000


def sky_camera_config(cam_cfg: dict) -> dict:
    """A copy of a camera rig (geometry.load_camera_config format) with every camera's pitch
    set to SKY_PITCH_DEG; position, roll, yaw and intrinsics unchanged."""
    out = {k: v for k, v in cam_cfg.items()}
    for cam in CAMERAS:
        out[cam] = {**cam_cfg[cam], "extrinsics": {**cam_cfg[cam]["extrinsics"], "pitch": SKY_PITCH_DEG}}
    return out


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: its index and scene type, the evaluation seed it is drawn from, and the side
    of the slot its start is on (+1: the car turns left into the slot, −1 right, 0 either).
    `split` names the generator's seed space its lot comes from: "test" for evaluation, "val"
    and "train" for closed-loop learning (`jparking.train.dagger`); no two splits share a lot.
    `scene_seed` / `start` pin the lot and the start pose (tests); by default both are drawn
    (see `resolve_episode`). `ablation` (one of ABLATIONS) is what the cameras show the
    planner; it changes nothing else of the episode."""

    index: int
    scene_type: str
    seed: int
    side: int = 0
    scene_seed: int | None = None
    start: tuple[float, float, float] | None = None
    split: str = "test"
    ablation: str = "none"

    def __post_init__(self):
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation = {self.ablation!r}: expected one of {list(ABLATIONS)}")


@dataclass
class EpisodeResult:
    """An episode's outcome and what happened: the scene (Scene.to_dict(); its `seed` is the lot
    actually used), start pose, the expert's path from the start (M, 3) (None when pinned
    episodes have none), driven rear-axle poses (T, 3) at TRACE_HZ, every plan as (time, world
    points (M, 2)), and the frames recorded for the animation as (time, pose (3,), images
    (4, h, w, 3) uint8)."""

    spec: EpisodeSpec
    outcome: EpisodeOutcome
    scene: dict
    start: np.ndarray
    expert_path: np.ndarray | None
    driven: np.ndarray
    plans: list[tuple[float, np.ndarray]] = field(default_factory=list)
    # (K, 4) world (x, y, yaw, time) of the car at each of its K re-plans: the states the
    # planner visited (what closed-loop learning labels).
    plan_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    frames: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)


def other_lot_spec(spec: EpisodeSpec) -> EpisodeSpec:
    """The episode whose lot and expert maneuver the "other-lot" ablation shows `spec`'s planner:
    the drawn episode (lot, start and expert maneuver, `resolve_episode`) of the same scene type,
    side and split, index + OTHER_LOT_INDEX_OFFSET, from the same seed (a pinned lot: its scene
    seed)."""
    seed = spec.seed if spec.scene_seed is None else spec.scene_seed
    return EpisodeSpec(index=spec.index + OTHER_LOT_INDEX_OFFSET, scene_type=spec.scene_type, seed=seed,
                       side=spec.side, split=spec.split)


def make_episodes(cfg: Config, episodes: int | None = None, scenes: Sequence[str] | None = None,
                  seed: int | None = None, split: str = "test") -> list[EpisodeSpec]:
    """Held-out episodes from `seed` (EvalConfig.seed by default): scene types cycle through
    `scenes` and the start alternates between the two sides of the slot (turning left into it
    for one round of scene types, then right)."""
    episodes = cfg.eval.episodes if episodes is None else episodes
    scenes = tuple(cfg.sim.scenes if scenes is None else scenes)
    seed = cfg.eval.seed if seed is None else seed
    bad = [s for s in scenes if s not in ("A", "B", "C")]
    if bad or not scenes:
        raise UserError(f"scenes = {list(scenes)}: expected a non-empty subset of A, B, C")
    if episodes < 1:
        raise UserError(f"episodes = {episodes}: expected at least 1")
    if split not in ("train", "val", "test"):
        raise ValueError(f"split = {split!r}: expected train, val or test")
    return [EpisodeSpec(index=i, scene_type=scenes[i % len(scenes)], seed=seed,
                        side=1 if (i // len(scenes)) % 2 == 0 else -1, split=split) for i in range(episodes)]


# Lots tried per episode, and starts per lot, before an episode is declared impossible.
MAX_LOTS = 20
MAX_STARTS = 10


def resolve_episode(spec: EpisodeSpec, cfg: Config):
    """(scene, start (3,), expert path (M, 3) or None) of an episode.

    Unpinned episodes draw lot `scene_seed(seed, spec.split, index, attempt)` of the generator —
    for evaluation a seed of the "test" split, which no training or validation lot can have
    whatever their seed — and starts from `sample_start` on the episode's side, keeping the first start from which
    the expert (with its steering reserve, `expert_sim_config`) finds a collision-free
    reverse-in maneuver, so that every counted episode can be parked, trying the next
    attempt's lot when a lot offers none.
    """
    from jparking.sim.expert import expert_sim_config, plan_reverse_in, sample_start
    from jparking.sim.generate import scene_seed
    from jparking.sim.scene import generate_scene

    if spec.scene_seed is not None:
        scene = generate_scene(spec.scene_seed, spec.scene_type, cfg.sim)
        if spec.start is not None:
            start = np.asarray(spec.start, np.float64)
        else:
            start = sample_start(scene, np.random.default_rng([spec.scene_seed, 11]), cfg.sim, side=spec.side)
        return scene, start, plan_reverse_in(scene, start, expert_sim_config(cfg.sim))
    for attempt in range(MAX_LOTS):
        sseed = scene_seed(spec.seed, spec.split, spec.index, attempt)
        scene = generate_scene(sseed, spec.scene_type, cfg.sim)
        rng = np.random.default_rng([sseed, 11])
        for _ in range(MAX_STARTS):
            try:
                start = sample_start(scene, rng, cfg.sim, side=spec.side)
            except RuntimeError:
                break
            path = plan_reverse_in(scene, start, expert_sim_config(cfg.sim))
            if path is not None:
                return scene, start, path
    raise RuntimeError(f"episode {spec.index} (scene {spec.scene_type}, seed {spec.seed}): no lot with a "
                       f"parkable start in {MAX_LOTS} attempts")


def slot_errors(scene, pose_xyyaw: np.ndarray, cfg: Config) -> tuple[float, float, float]:
    """(lateral m, longitudinal m, yaw deg) of the car's footprint centre in the target slot's
    frame (x along the parked heading, origin at the slot centre)."""
    slot = scene.target
    x, y, yaw = pose_xyyaw
    offset = cfg.sim.length / 2 - cfg.sim.rear_overhang  # rear axle -> footprint centre
    lon, lat = slot.to_slot_frame(np.array([x + offset * math.cos(yaw), y + offset * math.sin(yaw)]))
    return float(lat), float(lon), float(math.degrees(wrap_angle(yaw - slot.yaw)))


class _Episode:
    """Mutable state of one running episode."""

    def __init__(self, spec: EpisodeSpec, cfg: Config, record_frames: bool, needs_images: bool):
        from jparking.sim.vehicle import obstacle_rects

        self.spec, self.cfg = spec, cfg
        self.scene, start, self.expert_path = resolve_episode(spec, cfg)
        self.rects = obstacle_rects(self.scene)  # once: the scene does not move
        start = np.asarray(start, np.float64)
        self.start = start
        self.car = Car(cfg.sim, start)
        self.ctl = Controller(cfg.eval, cfg.sim)
        self.renderer = None
        cam_cfg = load_camera_config(cfg.sim.camera_config)
        self.render_size = render_size_for(cam_cfg, cfg.sim.render_size)
        # "other-lot": the lot shown, its expert's poses and their distances from its start.
        self.other_path = self.other_dist = None
        self.distance = 0.0  # driven since the start (m, either direction)
        if (needs_images or record_frames) and spec.ablation != "blank":
            from jparking.sim.renderer import Renderer
            if spec.ablation == "sky":
                cam_cfg = sky_camera_config(cam_cfg)
            shown = self.scene
            if spec.ablation == "other-lot":
                shown, _, self.other_path = resolve_episode(other_lot_spec(spec), cfg)
                steps = np.hypot(*np.diff(self.other_path[:, :2], axis=0).T)
                self.other_dist = np.concatenate([[0.0], np.cumsum(steps)])
            self.renderer = Renderer(shown, cam_cfg, render_size=self.render_size)
        self.record_frames = record_frames
        self.target_xy = np.asarray(self.scene.target_pose(), np.float64)[:2]
        self.target_yaw = float(self.scene.target_pose()[2])
        self.stopped_for = 0.0
        self.stop_time = 0.0
        self.outcome: EpisodeOutcome | None = None
        self.driven = [start.copy()]
        self.plans: list[tuple[float, np.ndarray]] = []
        self.plan_poses: list[np.ndarray] = []
        self.frames: list[tuple[float, np.ndarray, np.ndarray]] = []

    def images(self) -> np.ndarray:
        """What the cameras show now: (4, H, W, 3) uint8, after the episode's ablation."""
        if self.spec.ablation == "blank":
            w, h = self.render_size
            return np.zeros((len(CAMERAS), int(h), int(w), 3), np.uint8)
        if self.other_path is not None:
            k = min(int(np.searchsorted(self.other_dist, self.distance)), len(self.other_path) - 1)
            return self.renderer.render(self.other_path[k])
        return self.renderer.render(self.car.pose)

    def observe(self, needs_images: bool) -> Observation:
        pose = self.car.pose
        self.plan_poses.append(np.array([*pose, self.car.time], np.float64))
        images = self.images() if needs_images else None
        return Observation(time_s=self.car.time, target_ego=se2_to_ego(pose, self.target_xy),
                           images=images, scene=self.scene, pose=pose,
                           target_yaw_ego=float(wrap_angle(self.target_yaw - pose[2])))

    def accept(self, plan: Plan | None) -> None:
        if plan is None:
            return
        self.ctl.set_plan(plan.xy, plan.yaw, self.car.odometry, plan.read_directions)
        x, y, yaw = self.car.pose
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.asarray(plan.xy) @ np.array([[c, s], [-s, c]]) + (x, y)
        self.plans.append((self.car.time, world))

    def frame(self, images: np.ndarray | None) -> None:
        import cv2

        if images is None:
            images = self.images()
        h, w = images.shape[1:3]
        size = (max(int(w * FRAME_SCALE), 1), max(int(h * FRAME_SCALE), 1))
        small = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])
        self.frames.append((self.car.time, self.car.pose, small))

    def step(self) -> None:
        from jparking.sim.vehicle import collisions

        cfg, car = self.cfg, self.car
        car.step(self.ctl.step(car.odometry, car.v, car.steer, cfg.sim.dt))
        self.distance += abs(car.v) * cfg.sim.dt
        steps = int(round(car.time / cfg.sim.dt))
        if steps % max(int(round(1.0 / (TRACE_HZ * cfg.sim.dt))), 1) == 0:
            self.driven.append(car.pose)
        if collisions(self.scene, car.pose[None], cfg.sim, 0.0, self.rects)[0]:
            self._end("collision", car.time)
            return
        if abs(car.v) < STOPPED_SPEED:
            if self.stopped_for == 0.0:
                self.stop_time = car.time
            self.stopped_for += cfg.sim.dt
            if self.stopped_for >= cfg.eval.hold_s - 1e-9:
                lat, lon, yaw_deg = slot_errors(self.scene, car.pose, cfg)
                e = cfg.eval
                cls = classify_stop(lat, lon, yaw_deg, self.scene.target.width, self.scene.target.depth,
                                    e.max_lateral_error, e.max_longitudinal_error, e.max_yaw_error_deg)
                self._end(cls, self.stop_time)
                return
        else:
            self.stopped_for = 0.0
        if car.time >= cfg.eval.timeout_s - 1e-9:
            self._end("timeout", car.time)

    def _end(self, outcome: str, time_s: float) -> None:
        lat, lon, yaw_deg = slot_errors(self.scene, self.car.pose, self.cfg)
        self.outcome = EpisodeOutcome(scene=self.spec.scene_type, outcome=outcome, time_s=float(time_s),
                                      lateral_m=lat, longitudinal_m=lon, yaw_deg=yaw_deg)
        self.driven.append(self.car.pose)

    def result(self) -> EpisodeResult:
        return EpisodeResult(spec=self.spec, outcome=self.outcome, scene=self.scene.to_dict(), start=self.start,
                             expert_path=self.expert_path, driven=np.array(self.driven), plans=self.plans,
                             plan_poses=np.array(self.plan_poses, np.float64).reshape(-1, 4), frames=self.frames)


def run_episodes(specs: Sequence[EpisodeSpec], planner: Planner, cfg: Config,
                 record_frames: Callable[[EpisodeSpec], bool] = lambda s: False,
                 on_done: Callable[[EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    """Run episodes in lockstep (one planner call per re-plan for all that are running) and
    return their results in the order of `specs`."""
    eps = [_Episode(s, cfg, record_frames(s), planner.needs_images) for s in specs]
    dt = cfg.sim.dt
    replan_every = max(int(round(1.0 / (cfg.eval.trajectory_pub_frequency * dt))), 1)
    frame_every = max(int(round(1.0 / (FRAME_HZ * dt))), 1)
    results: list[EpisodeResult | None] = [None] * len(eps)
    step = 0
    while True:
        running = [i for i, e in enumerate(eps) if e.outcome is None]
        if not running:
            break
        images = {}
        if step % replan_every == 0:
            obs = [eps[i].observe(planner.needs_images) for i in running]
            for i, o, plan in zip(running, obs, planner.plan(obs)):
                eps[i].accept(plan)
                images[i] = o.images
        if step % frame_every == 0:
            for i in running:
                if eps[i].record_frames:
                    eps[i].frame(images.get(i))
        for i in running:
            eps[i].step()
            if eps[i].outcome is not None:
                if eps[i].record_frames:
                    eps[i].frame(None)
                results[i] = eps[i].result()
                if on_done is not None:
                    on_done(results[i])
                eps[i] = _Finished(eps[i].outcome)  # free the renderer and the trace
        step += 1
    return results


class _Finished:
    def __init__(self, outcome):
        self.outcome = outcome
