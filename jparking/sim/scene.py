"""Procedural parking lots (docs/design.md §8): slots, parked cars, pillars, walls, light — plain data.

The world frame is the lot's own frame: the aisle runs along world x, centred on y = 0, between
two rows of perpendicular slots. Row +1 lies at y > 0 (slot mouths at y = +aisle/2), row −1 at
y < 0. A slot's `yaw` is the heading of a car parked nose-out in it after reversing in, i.e. it
points from the slot towards the aisle (−π/2 for row +1, +π/2 for row −1; with
`sim.slot_lean_deg` the rows lean by a drawn angle λ, −π/2 + λ and π/2 − λ, and a slot's
mouth corner nearest the aisle lies on its edge).

Scenes follow the paper's categories:
- A: nothing beside the target slot (its neighbours are empty, no pillar or wall next to it);
- B: a parked car in the left and/or right neighbour slot;
- C: a wall, pillar(s) or an obstacle close to the target slot.
Ground lots ("ground") have a sky and optional kerbs; underground garages ("underground") have a
ceiling, back and end walls, pillar gaps every few slots and dimmer, warmer or colder light.

A `Scene` holds only floats, ints, strings and lists of small dataclasses, so `to_dict()` is
JSON-serialisable and `Scene.from_dict(scene.to_dict()) == scene` exactly (floats survive JSON
round trips bit for bit). Everything a renderer needs that is not geometry (textures, stains,
line wear) is derived from `texture_seed`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from jparking.config import SimConfig


def rects_overlap(a: "Box", b: "Box", margin: float = 0.0) -> bool:
    """Whether two boxes' footprints (oriented rectangles) overlap, by separating axes."""
    pa, pb = a.corners, b.corners
    for poly in (pa, pb):
        for i in range(2):
            axis = poly[i + 1] - poly[i]
            axis = np.array([-axis[1], axis[0]]) / np.hypot(*axis)
            qa, qb = pa @ axis, pb @ axis
            if qa.max() + margin < qb.min() or qb.max() + margin < qa.min():
                return False
    return True

SCENE_TYPES = ("A", "B", "C")
KINDS = ("ground", "underground")


def _f(x) -> float:
    return float(x)


def _t(xs) -> tuple[float, ...]:
    return tuple(float(v) for v in xs)


@dataclass
class Slot:
    """A painted slot (perpendicular to the aisle, or leaning). center: (x, y) world metres; yaw: heading (rad) of a car
    parked nose-out in it (slot -> aisle); width across, depth along the heading (metres)."""

    center: tuple[float, float]
    yaw: float
    width: float
    depth: float
    row: int = 1  # +1: y > 0 side of the aisle, -1: y < 0 side
    index: int = 0  # position along the row

    def __post_init__(self):
        self.center = _t(self.center)
        self.yaw, self.width, self.depth = _f(self.yaw), _f(self.width), _f(self.depth)
        self.row, self.index = int(self.row), int(self.index)

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) world corners: back-right, mouth-right, mouth-left, back-left (counter-clockwise,
        'right'/'left' as seen by a car parked nose-out)."""
        return _rect_corners(self.center, self.yaw, self.depth, self.width)

    def to_slot_frame(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> slot frame: x along `yaw` (towards the aisle), y to the left."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        d = np.asarray(xy, np.float64) - self.center
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


@dataclass
class Box:
    """A vertical box: footprint centre (x, y), yaw (rad), length along yaw, width across, height,
    bottom z0 (metres), RGB colour in [0, 1], and a kind (car_body, car_cabin, wheels, pillar,
    wall, obstacle, building). Footprints of different objects never overlap."""

    center: tuple[float, float]
    yaw: float
    length: float
    width: float
    height: float
    z0: float = 0.0
    color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    kind: str = "obstacle"
    # Boxes of one object (a car's body, cabin, wheels) share a group >= 0; they are stacked
    # (disjoint z ranges) and their footprints lie inside the largest one. -1: on its own.
    group: int = -1

    def __post_init__(self):
        self.center = _t(self.center)
        self.color = _t(self.color)
        self.group = int(self.group)
        for name in ("yaw", "length", "width", "height", "z0"):
            setattr(self, name, _f(getattr(self, name)))

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) world corners of the footprint, counter-clockwise."""
        return _rect_corners(self.center, self.yaw, self.length, self.width)

    @property
    def vertices(self) -> np.ndarray:
        """(8, 3) world vertices: the footprint at z0, then at z0 + height."""
        c = self.corners
        lo = np.concatenate([c, np.full((4, 1), self.z0)], 1)
        hi = np.concatenate([c, np.full((4, 1), self.z0 + self.height)], 1)
        return np.concatenate([lo, hi], 0)


@dataclass
class Scene:
    """One parking world. Lengths in metres, angles in radians, colours RGB in [0, 1]."""

    seed: int
    scene_type: str  # "A", "B" or "C"
    kind: str  # "ground" or "underground"
    slots: list[Slot]
    target_index: int
    obstacles: list[Box]
    aisle_width: float
    line_width: float
    line_color: tuple[float, float, float]
    line_style: str  # "open": side + back lines; "box": also the mouth line
    line_wear: float  # 0 = fresh paint, 1 = almost gone
    ground_color: tuple[float, float, float]
    ground_roughness: float  # amplitude of the asphalt/concrete texture
    stains: float  # density of oil stains and patches
    light_level: float  # overall brightness multiplier
    light_color: tuple[float, float, float]
    sun_dir: tuple[float, float, float]  # unit vector towards the main light
    ambient: float  # share of the light that does not depend on the face orientation
    ceiling_height: float  # underground only (0 for ground lots)
    sky_color: tuple[float, float, float]  # ground lots: zenith; underground: ceiling colour
    bounds: tuple[float, float, float, float]  # textured ground: xmin, xmax, ymin, ymax
    texture_seed: int
    # Car geometry that `target_pose` centres in the slot (copied from the SimConfig used).
    car_length: float = 4.7
    car_rear_overhang: float = 1.0
    feature: str = ""  # scene C: what is near the slot ("side_wall", "pillar", "back_wall", "obstacle")

    def __post_init__(self):
        self.slots = [s if isinstance(s, Slot) else Slot(**s) for s in self.slots]
        self.obstacles = [b if isinstance(b, Box) else Box(**b) for b in self.obstacles]
        for name in ("line_color", "ground_color", "light_color", "sun_dir", "sky_color", "bounds"):
            setattr(self, name, _t(getattr(self, name)))
        for name in ("aisle_width", "line_width", "line_wear", "ground_roughness", "stains",
                     "light_level", "ambient", "ceiling_height", "car_length", "car_rear_overhang"):
            setattr(self, name, _f(getattr(self, name)))
        self.seed, self.target_index, self.texture_seed = int(self.seed), int(self.target_index), int(self.texture_seed)

    @property
    def target(self) -> Slot:
        return self.slots[self.target_index]

    def target_pose(self, sim_cfg: SimConfig | None = None) -> np.ndarray:
        """(3,) world (x, y, yaw) of the rear axle of a car parked centred in the target slot,
        nose towards the aisle. The car's geometry is the scene's (or `sim_cfg`'s)."""
        length = self.car_length if sim_cfg is None else sim_cfg.length
        overhang = self.car_rear_overhang if sim_cfg is None else sim_cfg.rear_overhang
        slot = self.target
        back = length / 2.0 - overhang  # rear axle sits this far behind the car's centre
        c, s = math.cos(slot.yaw), math.sin(slot.yaw)
        return np.array([slot.center[0] - back * c, slot.center[1] - back * s, slot.yaw])

    def to_dict(self) -> dict:
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "Scene":
        return cls(**d)


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _rect_corners(center, yaw, length, width) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    ux, uy = np.array([c, s]), np.array([-s, c])
    hl, hw = length / 2.0, width / 2.0
    ctr = np.asarray(center, np.float64)
    return np.stack([ctr - hl * ux - hw * uy, ctr + hl * ux - hw * uy,
                     ctr + hl * ux + hw * uy, ctr - hl * ux + hw * uy])


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------

CAR_PAINTS = np.array([  # common car colours, RGB in [0, 1]
    (0.92, 0.92, 0.93), (0.08, 0.08, 0.09), (0.55, 0.56, 0.58), (0.75, 0.76, 0.78),
    (0.55, 0.08, 0.08), (0.10, 0.18, 0.45), (0.20, 0.30, 0.22), (0.80, 0.65, 0.25),
    (0.35, 0.22, 0.15), (0.25, 0.45, 0.65), (0.85, 0.35, 0.10), (0.40, 0.40, 0.45)])


def generate_scene(seed: int, scene_type: str, sim_cfg: SimConfig | None = None,
                   kind: str | None = None) -> Scene:
    """A random lot from `seed`; `scene_type` is the paper's A, B or C; `kind` forces a ground or
    underground lot (default: drawn, 50/50)."""
    if scene_type not in SCENE_TYPES:
        raise ValueError(f"scene_type {scene_type!r}: expected one of {list(SCENE_TYPES)}")
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind {kind!r}: expected one of {list(KINDS)}")
    sim_cfg = sim_cfg or SimConfig()
    rng = np.random.default_rng([int(seed), SCENE_TYPES.index(scene_type)])
    if kind is None:
        kind = KINDS[int(rng.integers(2))]
    under = kind == "underground"
    # Clutter draws come from a stream of their own, so that lots without clutter stay the
    # same lots whatever its probabilities.
    clutter = np.random.default_rng([int(seed), SCENE_TYPES.index(scene_type), 99])

    aisle = rng.uniform(5.8, 7.0)
    slot_w = rng.uniform(2.45, 2.8)
    depth = rng.uniform(5.0, 5.6)
    line_w = rng.uniform(0.12, 0.20)
    n_per_row = int(rng.integers(9, 14))
    group = int(rng.integers(2, 4)) if under else 0  # slots between pillar gaps
    gap = rng.uniform(0.6, 0.9) if under else 0.0
    feature = ""
    if scene_type == "C":
        choices = ["side_wall", "back_wall", "obstacle", "pillar"]
        feature = choices[int(rng.integers(len(choices)))]

    target_row = 1 if rng.random() < 0.5 else -1
    has_opposite = under or rng.random() < 0.75
    rows = (1, -1) if has_opposite else (target_row,)

    # Leaning rows (sim.slot_lean_deg): a stream of their own, drawn only when asked, so that
    # perpendicular lots stay the same lots. Each slot is its rectangle turned by the lean; along
    # the aisle the slots then repeat every width / cos(lean), and a row reaches `extent` deep.
    lean = 0.0
    if sim_cfg.slot_lean_deg > 0:
        lean_rng = np.random.default_rng([int(seed), SCENE_TYPES.index(scene_type), 98])
        lean = math.radians(lean_rng.uniform(-sim_cfg.slot_lean_deg, sim_cfg.slot_lean_deg))
    along = 1.0 / math.cos(lean)  # exactly 1 without a lean, as extent is then exactly depth
    extent = depth * math.cos(lean) + slot_w * abs(math.sin(lean))

    # Slot x positions along each row: uniform pitch, plus pillar gaps every `group` slots.
    def row_xs(n: int, shift: float) -> list[float]:
        xs, x = [], 0.0
        for i in range(n):
            if group and i and i % group == 0:
                x += gap * along
            xs.append(x)
            x += slot_w * along
        xs = np.asarray(xs)
        return list(xs - xs.mean() + shift)

    target_i = n_per_row // 2 + int(rng.integers(-1, 2))
    if group:  # scene A: the target mid-group (no pillar beside it); C with pillars: at a group end
        if scene_type == "C" and feature == "pillar":
            target_i = (target_i // group) * group + (0 if rng.random() < 0.5 else group - 1)
        elif group == 3:
            target_i = (target_i // group) * group + 1
        target_i = min(max(target_i, 1), n_per_row - 2)
    if scene_type == "C" and feature == "side_wall":
        # the target is the last slot before a wall that closes the row on one side
        wall_side = 1 if rng.random() < 0.5 else -1
    slots: list[Slot] = []
    target_index = -1
    for row in rows:
        xs = row_xs(n_per_row, 0.0 if row == target_row else rng.uniform(-0.5, 0.5) * slot_w)
        # row +1 turned by +lean, row -1 by -lean: mirror images across the aisle
        yaw = (-math.pi / 2 if row == 1 else math.pi / 2) + row * lean
        cy = row * (aisle / 2 + extent / 2)
        for i, x in enumerate(xs):
            if row == target_row and scene_type == "C" and feature == "side_wall":
                # drop the slots beyond the wall (the row ends at the target)
                if (i - target_i) * wall_side > 0:
                    continue
            if row == target_row and i == target_i:
                target_index = len(slots)
            slots.append(Slot((x, cy), yaw, slot_w, depth, row, i))
    assert target_index >= 0
    target = slots[target_index]
    tx, ty = target.center

    obstacles: list[Box] = []
    cars: list[list[Box]] = []
    occupancy = rng.uniform(0.3, 0.85)
    # which neighbours of the target hold cars
    nb_left = nb_right = False
    if scene_type == "B":
        r = rng.random()
        nb_left, nb_right = (True, True) if r < 0.5 else ((True, False) if r < 0.75 else (False, True))
    elif scene_type == "C":
        nb_left, nb_right = rng.random() < 0.4, rng.random() < 0.4
    for k, slot in enumerate(slots):
        if k == target_index:
            continue
        same_row = slot.row == target.row
        di = slot.index - target.index if same_row else None
        if same_row and abs(di) == 1:
            # "left"/"right" as the driver of the parked car sees them (nose-out): for row +1
            # (yaw -pi/2) the car's left is +x.
            left_is_plus = target.row == 1
            is_left = (di > 0) == left_is_plus
            occupied = nb_left if is_left else nb_right
            if scene_type == "A":
                occupied = False
        else:
            occupied = rng.random() < occupancy
        if occupied:
            car = _parked_car(slot, rng)
            if same_row and abs(di) == 1 and clutter.random() < sim_cfg.misparked_prob:
                car = _misparked(car, slot, target, clutter)
            cars.append(car)

    if under:
        h = rng.uniform(2.6, 3.3)
        wall_col = _jitter(rng, (0.70, 0.70, 0.68), 0.08)
        pillar_col = _jitter(rng, (0.75, 0.74, 0.70), 0.08)
        row_ends = [min(s.center[0] for s in slots) - slot_w / 2, max(s.center[0] for s in slots) + slot_w / 2]
        x0, x1 = row_ends[0] - rng.uniform(3, 8), row_ends[1] + rng.uniform(3, 8)
        # back walls behind both rows (right behind the slots for a scene-C "back_wall") and end
        # walls; they touch but do not overlap
        back = aisle / 2 + extent + (rng.uniform(0.1, 0.35) if feature == "back_wall" else rng.uniform(0.3, 0.8))
        for row in (1, -1):
            obstacles.append(Box((0.5 * (x0 + x1), row * (back + 0.15)), 0.0, x1 - x0, 0.3, h, 0.0, wall_col, "wall"))
        for x in (x0, x1):
            obstacles.append(Box((x + 0.15 * np.sign(x), 0.0), 0.0, 0.3, 2 * back + 0.6, h, 0.0, wall_col, "wall"))
        # pillars in the gaps between slot groups, near the mouth, skipped beside an A/B target
        for row in rows:
            row_slots = sorted((s for s in slots if s.row == row), key=lambda s: s.index)
            for a, b in zip(row_slots, row_slots[1:]):
                if b.index % group or b.index == 0:
                    continue
                gx = 0.5 * (a.center[0] + a.width / 2 + b.center[0] - b.width / 2)
                near_target = target_index in (slots.index(a), slots.index(b))
                if near_target and scene_type != "C":
                    continue
                size = min(gap - 0.05, rng.uniform(0.45, 0.7))
                inset = rng.uniform(0.3, 0.9)
                gy = row * (aisle / 2 + inset)
                if lean:  # in the gap's strip, `inset` in from the middle of the two slots' mouths
                    ax, ay = math.cos(a.yaw), math.sin(a.yaw)
                    mx = 0.5 * (a.center[0] + b.center[0]) + ax * depth / 2
                    my = 0.5 * (a.center[1] + b.center[1]) + ay * depth / 2
                    gx, gy = mx - ax * inset, my - ay * inset
                obstacles.append(Box((gx, gy), 0.0, size, size, h, 0.0, pillar_col, "pillar"))
        bounds = (x0 - 1.0, x1 + 1.0, -back - 1.0, back + 1.0)
        light_level = rng.uniform(0.6, 0.9)
        light_color = _jitter(rng, (1.0, 0.97, 0.9) if rng.random() < 0.5 else (0.9, 0.97, 1.0), 0.04)
        az = rng.uniform(0, 2 * math.pi)  # ceiling lamps: mostly from above
        sun = (0.5 * math.cos(az), 0.5 * math.sin(az), 0.866)
        ambient = rng.uniform(0.5, 0.7)
        sky = _jitter(rng, (0.6, 0.6, 0.58), 0.08)
        ground = _jitter(rng, (0.45, 0.46, 0.45) if rng.random() < 0.6 else (0.40, 0.48, 0.42), 0.06)
    else:
        h = 0.0
        x_lo = min(s.center[0] for s in slots) - slot_w / 2
        x_hi = max(s.center[0] for s in slots) + slot_w / 2
        ymax = aisle / 2 + extent + 3.0
        bounds = (x_lo - 8.0, x_hi + 8.0, -ymax - 6.0, ymax + 6.0)
        # a few buildings/hedges around the lot so the horizon has structure
        for row in (1, -1):
            yb = row * (ymax + rng.uniform(3, 8))
            for _ in range(int(rng.integers(1, 4))):
                w = rng.uniform(6, 20)
                obstacles.append(Box((rng.uniform(bounds[0], bounds[1]), yb + row * 3), 0.0, w, 6.0,
                                     rng.uniform(3, 12), 0.0, _jitter(rng, (0.65, 0.6, 0.55), 0.15), "building"))
        light_level = rng.uniform(0.8, 1.15)
        light_color = _jitter(rng, (1.0, 0.98, 0.94), 0.04)
        az, el = rng.uniform(0, 2 * math.pi), rng.uniform(0.4, 1.2)
        sun = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        ambient = rng.uniform(0.45, 0.65)
        sky = _jitter(rng, (0.55, 0.70, 0.90), 0.08)
        ground = _jitter(rng, (0.33, 0.33, 0.34), 0.05)

    extra = []
    if scene_type == "C":
        extra = _scene_c_feature(feature, target, rng, under, h, locals().get("wall_side", 1))
    if scene_type != "A" and clutter.random() < sim_cfg.aisle_obstacle_prob:  # A: nothing near the target
        extra.append(_aisle_obstacle(target, aisle, clutter))
    # objects never overlap (the renderer's depth order relies on it): keep walls, then the
    # scene-C feature, then pillars and buildings, then cars, dropping whatever overlaps
    walls = [b for b in obstacles if b.kind == "wall"]
    others = [b for b in obstacles if b.kind != "wall"]
    kept: list[Box] = list(walls)
    for obj in [[b] for b in extra] + [[b] for b in others] + cars:
        if not any(rects_overlap(obj[0], k) for k in kept):
            kept += obj
    obstacles = []
    for g, obj in enumerate(_objects(kept)):
        obstacles += [dataclasses.replace(b, group=g) if len(obj) > 1 else b for b in obj]

    line_color = (0.92, 0.92, 0.88) if rng.random() < 0.7 else (0.92, 0.78, 0.20)
    return Scene(
        seed=int(seed), scene_type=scene_type, kind=kind, slots=slots, target_index=target_index,
        obstacles=obstacles, aisle_width=aisle, line_width=line_w, line_color=_jitter(rng, line_color, 0.03),
        line_style="box" if rng.random() < 0.35 else "open", line_wear=rng.uniform(0.0, 0.45),
        ground_color=ground, ground_roughness=rng.uniform(0.03, 0.10), stains=rng.uniform(0.0, 1.0),
        light_level=light_level, light_color=light_color, sun_dir=sun, ambient=ambient,
        ceiling_height=h, sky_color=sky, bounds=bounds, texture_seed=int(rng.integers(2**31)),
        car_length=sim_cfg.length, car_rear_overhang=sim_cfg.rear_overhang, feature=feature)


def _objects(boxes: list[Box]) -> list[list[Box]]:
    """Group consecutive boxes of one car (a body followed by its cabin and wheels)."""
    objs: list[list[Box]] = []
    for b in boxes:
        if b.kind in ("car_cabin", "wheels") and objs and objs[-1][0].kind == "car_body":
            objs[-1].append(b)
        else:
            objs.append([b])
    return objs


def _jitter(rng, rgb, amount) -> tuple[float, float, float]:
    """Vary a colour's brightness by up to ±amount and its tint by a quarter of that."""
    common = rng.uniform(-amount, amount)
    return tuple(float(np.clip(c + common + rng.uniform(-amount / 4, amount / 4), 0.0, 1.0)) for c in rgb)


def _parked_car(slot: Slot, rng) -> list[Box]:
    """Body, cabin and two axle (wheel) boxes of a car parked in `slot`, nose in or out."""
    length = rng.uniform(4.2, min(4.9, slot.depth - 0.2))
    width = rng.uniform(1.72, min(1.95, slot.width - 0.35))
    yaw = slot.yaw + (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.025)
    c, s = math.cos(slot.yaw), math.sin(slot.yaw)
    along = rng.uniform(-0.15, 0.15) + (slot.depth - length) / 2 * (1 if rng.random() < 0.3 else -0.3)
    across = rng.uniform(-0.12, 0.12)
    cx = slot.center[0] + along * c - across * s
    cy = slot.center[1] + along * s + across * c
    paint = CAR_PAINTS[int(rng.integers(len(CAR_PAINTS)))]
    paint = tuple(np.clip(paint + rng.uniform(-0.04, 0.04, 3), 0, 1))
    clearance = rng.uniform(0.18, 0.28)
    body_h = rng.uniform(0.6, 0.85)
    cabin_l = length * rng.uniform(0.45, 0.58)
    cabin_h = rng.uniform(0.42, 0.62)
    cabin_off = rng.uniform(-0.45, -0.1)  # cabins sit towards the rear
    hc, hs = math.cos(yaw), math.sin(yaw)
    glass = tuple(np.clip(np.array((0.12, 0.14, 0.17)) + rng.uniform(-0.03, 0.03, 3), 0, 1))
    boxes = [
        Box((cx, cy), yaw, length, width, body_h, clearance, paint, "car_body"),
        Box((cx + cabin_off * hc, cy + cabin_off * hs), yaw, cabin_l, width * 0.86, cabin_h,
            clearance + body_h, glass, "car_cabin"),
    ]
    wheel = 0.62  # the visible part of each axle's wheels, under the body
    for off in (length / 2 - 0.85, -(length / 2 - 0.8)):
        boxes.append(Box((cx + off * hc, cy + off * hs), yaw, wheel, width - 0.04, clearance, 0.0,
                         (0.04, 0.04, 0.045), "wheels"))
    return boxes


def _misparked(car: list[Box], slot: Slot, target: Slot, rng) -> list[Box]:
    """The boxes of a car in `slot` (a neighbour of `target`) moved as if parked over the
    line: up to 0.35 m towards the target, 0.3–1.2 m out of its slot into the aisle, turned up
    to 6° about its centre."""
    toward = np.sign(np.subtract(target.center, slot.center)[0])  # neighbours share the row's y
    shift = np.array([toward * rng.uniform(0.1, 0.35), 0.0])
    c, s = math.cos(slot.yaw), math.sin(slot.yaw)  # the slot's axis points out into the aisle
    shift += rng.uniform(0.3, 1.2) * np.array([c, s])
    turn = math.radians(rng.uniform(-6.0, 6.0))
    pivot = np.asarray(car[0].center)
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    return [dataclasses.replace(b, center=tuple(pivot + rot @ (np.asarray(b.center) - pivot) + shift),
                                yaw=b.yaw + turn) for b in car]


def _aisle_obstacle(target: Slot, aisle: float, rng) -> Box:
    """A crate or cone cluster standing in the aisle in front of a slot next to the target (one
    or two slots along, either side), 0.2–1.6 m out from the slot mouths."""
    c, s = math.cos(target.yaw), math.sin(target.yaw)  # towards the aisle
    lx, ly = -s, c
    along = (1 if rng.random() < 0.5 else -1) * target.width * rng.uniform(0.8, 2.2)
    size_l, size_w = rng.uniform(0.4, 1.0), rng.uniform(0.4, 0.9)
    out = target.depth / 2 + min(rng.uniform(0.2, 1.6), aisle / 2 - 1.0) + size_w / 2
    tx, ty = target.center
    col = _jitter(rng, (0.9, 0.4, 0.08) if rng.random() < 0.6 else (0.55, 0.5, 0.35), 0.08)
    return Box((tx + out * c + along * lx, ty + out * s + along * ly), rng.uniform(0, math.pi), size_l, size_w,
               rng.uniform(0.6, 1.1), 0.0, col, "obstacle")


def _scene_c_feature(feature, target: Slot, rng, under, ceiling_h, wall_side) -> list[Box]:
    """Scene C: a wall, pillar(s) or an obstacle close to the target slot."""
    c, s = math.cos(target.yaw), math.sin(target.yaw)  # slot axis (towards the aisle)
    lx, ly = -s, c  # slot's left
    tx, ty = target.center
    gray = _jitter(rng, (0.68, 0.67, 0.64), 0.1)
    if feature == "back_wall":
        if under:
            return []  # the garage's back wall was moved right behind the slots
        d = target.depth / 2 + rng.uniform(0.1, 0.35) + 0.15
        h = ceiling_h if under else rng.uniform(1.2, 2.5)
        return [Box((tx - d * c, ty - d * s), target.yaw + math.pi / 2, target.width * rng.uniform(3, 7), 0.3,
                    h, 0.0, gray, "wall")]
    if feature == "side_wall":
        # the row ends at the target: a wall along its side beyond the last slot, wall_side in x
        off = target.width / 2 + rng.uniform(0.15, 0.35) + 0.15
        h = ceiling_h if under else rng.uniform(1.2, 2.5)
        return [Box((tx + wall_side * off, ty), 0.0, 0.3, target.depth + rng.uniform(0.0, 0.5), h, 0.0, gray, "wall")]
    if feature == "pillar":
        if under:
            return []  # the target sits at the end of a slot group, beside a gap pillar
        boxes = []
        sides = (1, -1) if rng.random() < 0.5 else ((1,) if rng.random() < 0.5 else (-1,))
        for side in sides:
            size = rng.uniform(0.4, 0.6)
            off = target.width / 2 + size / 2 + rng.uniform(0.05, 0.2)
            along = target.depth / 2 - rng.uniform(0.3, 1.5)
            h = ceiling_h if under else rng.uniform(2.5, 4.0)
            boxes.append(Box((tx + side * off * lx + along * c, ty + side * off * ly + along * s), target.yaw,
                             size, size, h, 0.0, gray, "pillar"))
        return boxes
    # obstacle: crates/barrier in a neighbour slot, next to the shared line
    side = 1 if rng.random() < 0.5 else -1
    size_l, size_w = rng.uniform(0.6, 1.6), rng.uniform(0.5, 1.0)
    off = target.width / 2 + size_w / 2 + rng.uniform(0.15, 0.5)
    along = rng.uniform(-1.5, 1.8)
    col = _jitter(rng, (0.85, 0.45, 0.1) if rng.random() < 0.5 else (0.3, 0.35, 0.6), 0.1)
    return [Box((tx + side * off * lx + along * c, ty + side * off * ly + along * s), target.yaw + rng.normal(0, 0.1),
                size_l, size_w, rng.uniform(0.5, 1.2), 0.0, col, "obstacle")]
