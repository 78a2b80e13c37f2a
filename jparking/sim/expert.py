"""The expert: collision-free reverse-in maneuvers into the target slot (docs/design.md §8).

A path driven in reverse from a start S to the goal G, with the car's heading unchanged, is the
same curve as a path driven *forwards* from G to S. So a reverse-only maneuver is a forward
Dubins path (arcs of radius R and straights: LSL, RSR, LSR, RSL, RLR, LRL) from G' to S, where
G' = G moved `straight` metres out of the slot along its axis: reversed, the car follows the
Dubins curve to G' and then backs straight into the slot for the last `straight` metres.

`plan_reverse_in` searches radii R >= the car's minimum turning radius (wheelbase / tan(max
steer)) × `min_radius_scale` and final straights, and returns the shortest collision-free
candidate (with a safety margin around the car), sampled every `path_step` metres of arc length.
With an `rng` it first tries a radius and straight drawn at random (the spread of a human
driver) and adds a small smooth lateral wobble that keeps the curvature within the car's limit.
It works from any pose from which such a maneuver exists — in the aisle, or half inside the
slot as a closed-loop re-planner — and returns None when none does. From a pose no reverse-in
maneuver leaves (turned in the slot's mouth, a corner against a neighbour), `plan_pullout`
first drives a short forward leg and reverses in from its end: one cusp.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from jparking.config import SimConfig
from jparking.geometry import wrap_angle
from jparking.sim import vehicle
from jparking.sim.scene import Scene

TWO_PI = 2 * math.pi
STRAIGHTS = (2.5, 2.0, 1.5, 1.0, 0.6, 0.3, 0.0)  # final straight lengths tried (m)
LONG_STRAIGHTS = (3.5, 3.0)  # tried first as well when the expert seeks clearance (sim.expert_clearance)
RADIUS_SCALES = (1.05, 1.15, 1.3, 1.5, 1.75, 1.0)  # × the minimum radius, tried in this order
MAX_TURN = 1.6 * math.pi  # reject paths that loop around (total |turning| above this)
MARGIN = 0.10  # clearance kept around the car while planning (m)
MIN_MARGIN = 0.03  # the oracle re-planner's fallback clearance (m)


# The oracle plans as if the steering stopped this much short of the car's limit (degrees): its
# shortest maneuvers turn at the minimum radius it is given, and a path at the car's very limit
# leaves the controller no steering to correct the smallest error with.
EXPERT_STEER_RESERVE_DEG = 3.0


def expert_sim_config(sim_cfg: SimConfig) -> SimConfig:
    """The car as the oracle (the closed-loop re-planner, the evaluation's expert, and the
    generator with `sim.expert_steer_reserve`) plans for it: the steering limit less
    EXPERT_STEER_RESERVE_DEG."""
    return dataclasses.replace(sim_cfg, max_steer_deg=sim_cfg.max_steer_deg - EXPERT_STEER_RESERVE_DEG)


def min_turning_radius(sim_cfg: SimConfig) -> float:
    return sim_cfg.wheelbase / math.tan(math.radians(sim_cfg.max_steer_deg))


# ----------------------------------------------------------------------------------------------
# Dubins paths
# ----------------------------------------------------------------------------------------------


def _mod2pi(a: float) -> float:
    return a % TWO_PI


def dubins_words(q0, q1, radius: float) -> list[tuple[str, tuple[float, float, float]]]:
    """All feasible Dubins words from pose q0 to q1 (x, y, yaw) with turning radius `radius`:
    [(word, (l1, l2, l3) in metres)]. Unverified here; `DubinsPath.end` checks the endpoint."""
    dx, dy = (q1[0] - q0[0]) / radius, (q1[1] - q0[1]) / radius
    d = math.hypot(dx, dy)
    th = math.atan2(dy, dx) if d > 1e-12 else 0.0
    a, b = _mod2pi(q0[2] - th), _mod2pi(q1[2] - th)
    sa, sb, ca, cb = math.sin(a), math.sin(b), math.cos(a), math.cos(b)
    cab = math.cos(a - b)
    out = []
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)  # LSL
    if p2 >= 0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        out.append(("LSL", (_mod2pi(-a + tmp), math.sqrt(p2), _mod2pi(b - tmp))))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)  # RSR
    if p2 >= 0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        out.append(("RSR", (_mod2pi(a - tmp), math.sqrt(p2), _mod2pi(-b + tmp))))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)  # LSR
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", (_mod2pi(-a + tmp), p, _mod2pi(-b + tmp))))
    p2 = d * d - 2 + 2 * cab - 2 * d * (sa + sb)  # RSL
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", (_mod2pi(a - tmp), p, _mod2pi(b - tmp))))
    tmp = (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8  # RLR
    if abs(tmp) <= 1:
        p = _mod2pi(TWO_PI - math.acos(tmp))
        t = _mod2pi(a - math.atan2(ca - cb, d - sa + sb) + p / 2)
        out.append(("RLR", (t, p, _mod2pi(a - b - t + p))))
    tmp = (6 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8  # LRL
    if abs(tmp) <= 1:
        p = _mod2pi(TWO_PI - math.acos(tmp))
        t = _mod2pi(-a - math.atan2(ca - cb, d + sa - sb) + p / 2)
        out.append(("LRL", (t, p, _mod2pi(-a + b - t + p))))
    return [(w, tuple(v * radius for v in ls)) for w, ls in out]


@dataclass(frozen=True)
class Segments:
    """A forward path from `start`: segments (kind, length m) with kind in L, S, R at `radius`."""

    start: tuple[float, float, float]
    kinds: tuple[str, ...]
    lengths: tuple[float, ...]
    radius: float

    @property
    def length(self) -> float:
        return float(sum(self.lengths))

    @property
    def turning(self) -> float:
        return float(sum(seg / self.radius for k, seg in zip(self.kinds, self.lengths) if k != "S"))

    def poses(self, s: np.ndarray) -> np.ndarray:
        """(len(s), 3) poses at arc lengths s (clipped to [0, length]) along the forward path."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        out = np.zeros((s.size, 3))
        x, y, th = self.start
        acc = 0.0
        for i, (k, seg_len) in enumerate(zip(self.kinds, self.lengths)):
            last = i == len(self.kinds) - 1
            sel = (s >= acc) & ((s < acc + seg_len) | last)
            ds = s[sel] - acc
            out[sel] = _advance(x, y, th, k, ds, self.radius)
            x, y, th = _advance(x, y, th, k, np.array([seg_len]), self.radius)[0]
            acc += seg_len
        return out

    @property
    def end(self) -> np.ndarray:
        return self.poses(np.array([self.length]))[0]


def _advance(x, y, th, kind, ds, radius) -> np.ndarray:
    ds = np.asarray(ds, np.float64)
    if kind == "S":
        return np.stack([x + ds * math.cos(th), y + ds * math.sin(th), np.full_like(ds, th)], -1)
    k = 1.0 if kind == "L" else -1.0
    th1 = th + k * ds / radius
    return np.stack([x + k * radius * (np.sin(th1) - math.sin(th)),
                     y - k * radius * (np.cos(th1) - math.cos(th)), th1], -1)


# ----------------------------------------------------------------------------------------------
# Reverse-in maneuvers
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Maneuver:
    """A reverse-in maneuver: `forward` is the path from the goal to the start; arc length u
    from the start corresponds to s = length − u on it. `wobble` = (u0, u1, amplitude): a smooth
    lateral offset amplitude·sin²(π(u − u0)/(u1 − u0)) on [u0, u1] (0 elsewhere)."""

    forward: Segments
    straight: float
    wobble: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def length(self) -> float:
        return self.forward.length

    @property
    def radius(self) -> float:
        return self.forward.radius

    def poses(self, u: np.ndarray) -> np.ndarray:
        """(len(u), 3) world poses at arc lengths u from the start (driving in reverse)."""
        u = np.clip(np.asarray(u, np.float64), 0.0, self.length)
        p = self.forward.poses(self.length - u)
        u0, u1, amp = self.wobble
        if amp and u1 > u0:
            w = np.clip((u - u0) / (u1 - u0), 0.0, 1.0)
            off = amp * np.sin(np.pi * w) ** 2
            doff = amp * np.pi / (u1 - u0) * np.sin(2 * np.pi * w) * ((w > 0) & (w < 1))
            nx, ny = -np.sin(p[:, 2]), np.cos(p[:, 2])
            p = p.copy()
            p[:, 0] += off * nx
            p[:, 1] += off * ny
            # the tangent turns by atan(d offset / d arc); u runs against the forward direction
            p[:, 2] = p[:, 2] - np.arctan(doff)
        p[:, 2] = wrap_angle(p[:, 2])
        return p

    def sample(self, step: float) -> np.ndarray:
        """Poses every `step` m of arc length from the start, ending exactly at the goal."""
        n = int(math.floor(self.length / step + 1e-9))
        u = np.arange(n + 1) * step
        if self.length - u[-1] > 1e-6:
            u = np.append(u, self.length)
        return self.poses(u)


def plan_reverse_in(scene: Scene, start_xyyaw, sim_cfg: SimConfig, rng: np.random.Generator | None = None,
                    margin: float = MARGIN) -> np.ndarray | None:
    """(M, 3) world (x, y, yaw) poses every `sim_cfg.path_step` m from `start_xyyaw` to
    `scene.target_pose()`, reverse driving only, collision-free, ending with a straight inside
    the slot; None if no such maneuver exists. `rng` adds human-like variation (see module)."""
    m = plan_maneuver(scene, start_xyyaw, sim_cfg, rng, margin)
    return None if m is None else m.sample(sim_cfg.path_step)


def plan_maneuver(scene: Scene, start_xyyaw, sim_cfg: SimConfig, rng: np.random.Generator | None = None,
                  margin: float = MARGIN, goal=None) -> Maneuver | None:
    """The `Maneuver` behind `plan_reverse_in` (to `goal`, default the parked pose). When
    nothing keeps `margin` clear, a re-plan without `rng` (the oracle's) settles for a third of it."""
    man = _plan(scene, start_xyyaw, sim_cfg, rng, margin, goal)
    if man is None and rng is None and margin > MIN_MARGIN:
        man = _plan(scene, start_xyyaw, sim_cfg, None, MIN_MARGIN, goal)
    return man


def goal_offsets(lateral_m: float, yaw_deg: float) -> list[tuple[float, float]]:
    """(lateral m, yaw deg) offsets of the parked pose that `plan_near_goal` tries: none first,
    then a 5 × 5 grid of steps of half the bounds, the nearest first (by |dy|/lateral_m +
    |dψ|/yaw_deg; a zero bound keeps that coordinate exact)."""
    steps = lambda b: [0.0, 0.5 * b, -0.5 * b, b, -b] if b > 0 else [0.0]
    size = lambda o: (abs(o[0]) / lateral_m if lateral_m > 0 else 0.0) + (abs(o[1]) / yaw_deg if yaw_deg > 0 else 0.0)
    return sorted(((dy, dpsi) for dy in steps(lateral_m) for dpsi in steps(yaw_deg)), key=size)  # stable


def plan_near_goal(scene: Scene, start_xyyaw, sim_cfg: SimConfig, lateral_m: float = 0.0,
                   yaw_deg: float = 0.0) -> tuple[Maneuver, tuple[float, float]] | tuple[None, None]:
    """The oracle of closed-loop learning: `plan_maneuver` (no `rng`) to the parked pose, or,
    when none exists, to the nearest parked pose moved across the slot by at most `lateral_m`
    metres and turned by at most `yaw_deg` degrees (`goal_offsets`) — a goal still inside the
    success tolerance, reachable from askew poses in the slot's mouth from which the exact one
    is not. Returns (maneuver, (lateral m, yaw deg) offset of its goal), or (None, None)."""
    goal = scene.target_pose(sim_cfg)
    c, s = math.cos(goal[2]), math.sin(goal[2])
    for dy, dpsi in goal_offsets(lateral_m, yaw_deg):
        g = np.array([goal[0] - s * dy, goal[1] + c * dy, goal[2] + math.radians(dpsi)])
        man = plan_maneuver(scene, start_xyyaw, sim_cfg, goal=g)
        if man is not None:
            return man, (dy, dpsi)
    return None, None


@dataclass(frozen=True)
class PullOut:
    """A forward leg from the start (`leg`, a `Segments` path driven forwards), then the
    reverse-in maneuver `rest` from the leg's end: arc length u from the start runs along the
    leg, then along `rest`. `radius`, `straight` and `wobble` are the reverse part's."""

    leg: Segments
    rest: Maneuver

    @property
    def length(self) -> float:
        return self.leg.length + self.rest.length

    @property
    def radius(self) -> float:
        return self.rest.radius

    @property
    def straight(self) -> float:
        return self.rest.straight

    @property
    def wobble(self) -> tuple[float, float, float]:
        return self.rest.wobble

    def poses(self, u: np.ndarray) -> np.ndarray:
        u = np.clip(np.asarray(u, np.float64), 0.0, self.length)
        on_leg = u <= self.leg.length
        out = np.empty((u.size, 3))
        out[on_leg] = self.leg.poses(u[on_leg])
        out[~on_leg] = self.rest.poses(u[~on_leg] - self.leg.length)
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    def sample(self, step: float) -> np.ndarray:
        """Poses every `step` m along the leg, the cusp itself, then every `step` m of `rest`."""
        n = int(math.floor(self.leg.length / step - 1e-9))
        leg = self.leg.poses(np.append(np.arange(n + 1) * step, self.leg.length))
        leg[:, 2] = wrap_angle(leg[:, 2])
        return np.concatenate([leg, self.rest.sample(step)[1:]])


def pullout_legs(max_leg_m: float, step: float = 0.5) -> list[float]:
    """The forward leg lengths `plan_pullout` tries: `step`, 2·`step`, … up to `max_leg_m`."""
    return [step * (i + 1) for i in range(int(math.floor(max_leg_m / step + 1e-9)))]


def plan_pullout(scene: Scene, start_xyyaw, sim_cfg: SimConfig, max_leg_m: float, lateral_m: float = 0.0,
                 yaw_deg: float = 0.0) -> tuple[PullOut, tuple[float, float]] | tuple[None, None]:
    """The oracle's way out of a pose from which `plan_near_goal` finds nothing: drive forward
    (straight, or on an arc of 1.05 × the minimum radius to either side) for the shortest leg
    of `pullout_legs(max_leg_m)` that keeps clear of everything and from whose end
    `plan_near_goal` reaches the goal; of the kinds that work at that length, the shortest in
    all. Returns (maneuver, goal offset) or (None, None)."""
    start = np.asarray(start_xyyaw, np.float64).reshape(3)
    radius = min_turning_radius(sim_cfg) * RADIUS_SCALES[0]
    rects = vehicle.obstacle_rects(scene)
    margin = MIN_MARGIN if not vehicle.collisions(scene, start[None], sim_cfg, MIN_MARGIN, rects)[0] else 0.0
    for length in pullout_legs(max_leg_m):
        found = []
        for kind in ("S", "L", "R"):
            leg = Segments(tuple(start), (kind,), (length,), radius)
            if vehicle.collisions(scene, leg.poses(np.arange(0.0, length + 1e-9, 0.05)), sim_cfg, margin, rects).any():
                continue
            rest, offset = plan_near_goal(scene, leg.end, sim_cfg, lateral_m, yaw_deg)
            if rest is not None:
                found.append((PullOut(leg, rest), offset))
        if found:
            return min(found, key=lambda f: f[0].length)
    return None, None


def _plan(scene: Scene, start_xyyaw, sim_cfg: SimConfig, rng, margin: float, goal=None) -> Maneuver | None:
    start = np.asarray(start_xyyaw, np.float64).reshape(3)
    goal = scene.target_pose(sim_cfg) if goal is None else np.asarray(goal, np.float64).reshape(3)
    r_min = min_turning_radius(sim_cfg)
    rects = vehicle.obstacle_rects(scene)
    # a start already touching the margin (e.g. a car deep in a tight slot) plans with less of it
    while margin > 0 and vehicle.collisions(scene, start[None], sim_cfg, margin, rects)[0]:
        margin = margin - 0.05 if margin > 0.05 else 0.0
    if vehicle.collisions(scene, start[None], sim_cfg, 0.0, rects)[0]:
        return None
    if np.hypot(*(start[:2] - goal[:2])) < 0.02 and abs(wrap_angle(start[2] - goal[2])) < math.radians(0.5):
        seg = Segments(tuple(goal), ("S",), (float(np.hypot(*(start[:2] - goal[:2]))),), r_min)
        return Maneuver(seg, seg.length)

    # candidate (radius, final straight) groups, tried in order: the human-like draw first, then
    # the longest straight that works with any radius (the config's smallest first, the car's
    # physical minimum last)
    lo_scale = sim_cfg.min_radius_scale
    scales = sorted({max(q, lo_scale) for q in RADIUS_SCALES if q > 1.0}) + ([1.0] if lo_scale > 1.0 else [])
    levels = tuple(v for v in sim_cfg.expert_clearance if v > margin)
    straights = LONG_STRAIGHTS + STRAIGHTS if levels else STRAIGHTS
    groups = [[(q * r_min, st) for q in scales] for st in straights]
    if rng is not None:
        groups.insert(0, [(float(rng.uniform(lo_scale, sim_cfg.max_radius_scale)) * r_min,
                           float(rng.uniform(1.0, 2.8)))])
    c, s = math.cos(goal[2]), math.sin(goal[2])
    finish = (lambda m: _with_wobble(m, scene, sim_cfg, rng, margin, rects, r_min)) if rng is not None else (lambda m: m)
    # with clearance levels: the first candidate keeping each level, and the first keeping none
    kept: list[Maneuver | None] = [None] * (len(levels) + 1)

    for group in groups:
        cands = []
        for radius, straight in group:
            g2 = (goal[0] + straight * c, goal[1] + straight * s, goal[2])
            for word, lengths in dubins_words(g2, start, radius):
                seg = Segments(tuple(goal), ("S", *word), (straight, *lengths), radius)
                if seg.turning > MAX_TURN:
                    continue
                cands.append(seg)
        # shortest first; each candidate's endpoint is verified before its collision check
        for seg in sorted(cands, key=lambda q: q.length + 0.5 * q.turning * q.radius):
            end = seg.end
            if np.hypot(*(end[:2] - start[:2])) > 1e-3 or abs(wrap_angle(end[2] - start[2])) > 1e-4:
                continue
            man = Maneuver(seg, seg.lengths[0])
            poses = man.sample(0.05)
            if vehicle.collisions(scene, poses, sim_cfg, margin, rects).any():
                continue
            if not levels:
                return finish(man)
            best = next((i for i, m in enumerate(kept) if m is not None), len(kept))
            approach = man.poses(np.arange(0.0, man.length - man.straight, 0.05))
            # the largest level this approach keeps, of those above the best found so far
            i = next((j for j in range(min(best, len(levels)))
                      if not vehicle.collisions(scene, approach, sim_cfg, levels[j], rects).any()), len(levels))
            if i == 0:
                return finish(man)
            if kept[i] is None:
                kept[i] = man
    found = next((m for m in kept if m is not None), None)
    return None if found is None else finish(found)


def _with_wobble(man: Maneuver, scene, sim_cfg, rng, margin, rects, r_min) -> Maneuver:
    """Add a smooth lateral wobble before the final straight if curvature and clearance allow."""
    span = man.length - man.straight - 0.3
    if span < 3.0:
        return man
    u0 = float(rng.uniform(0.0, min(span / 3, span - 2.5)))  # leaves >= 2.5 m for the wobble
    u1 = float(u0 + rng.uniform(2.5, span - u0))
    # |offset''| <= 2·amp·(π/L)²; keep the total curvature under 1/r_min with some room
    room = 1.0 / r_min - 1.0 / man.radius
    amp_max = 0.5 * room / (2 * (math.pi / (u1 - u0)) ** 2) if room > 0 else 0.0
    amp = float(np.clip(rng.normal(0.0, 0.04), -0.08, 0.08))
    amp = float(np.clip(amp, -amp_max, amp_max))
    if abs(amp) < 1e-3:
        return man
    wob = Maneuver(man.forward, man.straight, (u0, u1, amp))
    if vehicle.collisions(scene, wob.sample(0.05), sim_cfg, margin, rects).any():
        return man
    return wob


# ----------------------------------------------------------------------------------------------
# Starts
# ----------------------------------------------------------------------------------------------


def sample_start(scene: Scene, rng: np.random.Generator, sim_cfg: SimConfig, side: int = 0,
                 yaw_change_deg: tuple[float, float] = (55.0, 130.0), max_tries: int = 200) -> np.ndarray:
    """(3,) a collision-free start pose in the aisle near the target, past the slot on either
    side, heading along the aisle (± a swing), such that the total yaw change to the parked
    pose lies in `yaw_change_deg` (the generator then keeps the tasks inside
    `sim.yaw_change_deg`). `side` +1 asks for a start from which the yaw grows to the parked pose
    (positive yaw change: a `_right` task in the reference's naming), −1 the other way, 0
    either."""
    goal = scene.target_pose(sim_cfg)
    slot = scene.target
    row = slot.row
    half_aisle = scene.aisle_width / 2
    rects = vehicle.obstacle_rects(scene)
    for _ in range(max_tries):
        direction = 1.0 if rng.random() < 0.5 else -1.0  # driving along +x or -x before reversing
        if side:  # the yaw change's sign is -row·direction
            direction = -float(np.sign(side)) * row
        base = 0.0 if direction > 0 else math.pi
        # a swing of the nose away from (or towards) the slot row before reversing
        swing = rng.uniform(-30.0, 25.0)
        # +swing turns the nose away from the slot row
        yaw = base - math.radians(swing) * row * direction
        change = math.degrees(wrap_angle(goal[2] - yaw))
        if not yaw_change_deg[0] <= abs(change) <= yaw_change_deg[1]:
            continue
        ahead = rng.uniform(1.5, 6.5)  # rear axle this far past the slot centre (m)
        x = slot.center[0] + direction * ahead
        # lateral: between the aisle centre and a bit towards the slot row
        y = row * rng.uniform(-0.6, 0.9) * min(1.0, half_aisle - 2.2) if half_aisle > 2.2 else 0.0
        y = float(np.clip(y, -half_aisle + 1.3, half_aisle - 1.3))
        start = np.array([x, y, float(wrap_angle(yaw))])
        if vehicle.collisions(scene, start[None], sim_cfg, MARGIN + 0.1, rects)[0]:
            continue
        return start
    raise RuntimeError(f"scene seed {scene.seed}: no collision-free start found in {max_tries} tries")


def yaw_change(path: np.ndarray) -> float:
    """Total signed yaw change along a path (radians, unwrapped)."""
    return float(np.sum(wrap_angle(np.diff(path[:, 2]))))
