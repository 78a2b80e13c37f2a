"""Trajectory tokens (docs/design.md §3), vectorised numpy.

Ser(v) = trunc(((v + xy_max) / (2·xy_max)) · (N − 1)) and its inverse
v = t / (N − 1) · 2·xy_max − xy_max. A sequence is [BOS, x1, y1, (p1), …, EOS, PAD, …] of length
item_number·points + 3, with BOS = N, EOS = N + 1, PAD = N + 2.
"""

from __future__ import annotations

import numpy as np


def tokenize(values: np.ndarray, token_nums: int, xy_max: float) -> np.ndarray:
    """Metres -> integer bins (truncation toward zero, as the reference's int cast)."""
    v = np.asarray(values, dtype=np.float64)
    if np.any(np.abs(v) > xy_max):
        raise ValueError(f"value {float(np.max(np.abs(v))):.3f} outside ±{xy_max} m cannot be tokenized")
    return np.trunc((v + xy_max) / (2 * xy_max) * (token_nums - 1)).astype(np.int32)


def detokenize(tokens, token_nums: int, xy_max: float):
    """Integer bins -> metres, float32: t · 2·xy_max / (N − 1) − xy_max. The project's one
    de-tokenisation: a numpy array gives numpy, a jax array (also under jit) gives jax."""
    t = tokens if hasattr(tokens, "astype") else np.asarray(tokens)
    return t.astype(np.float32) * np.float32(2.0 * xy_max / (token_nums - 1)) - np.float32(xy_max)


# The reference's loader reads a task only when its yaw change lies strictly inside this range
# (degrees; it raises on any other task). Its data toolkit keeps 50-135 degrees.
REFERENCE_YAW_CHANGE_DEG = (60.0, 120.0)


def task_yaw_change(yaw_first_deg: float, yaw_last_deg: float) -> float:
    """A task's yaw change as the reference's loader computes it: the last frame's yaw minus the
    first's, in degrees as stored in measurements/*.json, wrapped once into (-180, 180]."""
    change = float(yaw_last_deg) - float(yaw_first_deg)
    if change <= -180.0:
        change += 360.0
    if change > 180.0:
        change -= 360.0
    return change


def task_direction(yaw_change_deg: float) -> str:
    """"right" for a positive yaw change, "left" otherwise: the reference's loader's names (and
    its toolkit's task-folder suffixes). They follow the stored yaw, not the steering."""
    return "right" if yaw_change_deg > 0 else "left"


def reference_reads(yaw_change_deg: float) -> bool:
    """Whether the reference's loader accepts a task of this yaw change (it raises otherwise)."""
    lo, hi = REFERENCE_YAW_CHANGE_DEG
    return lo < abs(yaw_change_deg) < hi


def progress(xy: np.ndarray, frames: np.ndarray, yaw_change_deg: float) -> np.ndarray:
    """Signed progress of task frames, as the reference's loader: 1 − (distance driven from the
    first frame to the frame) / (total distance), the distance summed over the ground-plane
    steps between consecutive frames; 1 at the task start falling to 0 at its end, negated
    when the task is a "left" one (`task_direction`). xy: (F, 2) positions of every frame."""
    xy = np.asarray(xy, dtype=np.float64)
    driven = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if not driven[-1] > 0:
        raise ValueError("the car does not move over the task (total distance 0): progress is undefined")
    p = 1.0 - driven[np.asarray(frames)] / driven[-1]
    return -p if task_direction(yaw_change_deg) == "left" else p


def make_sequence(points: np.ndarray, num_valid: int, *, token_nums: int, xy_max: float,
                  item_number: int = 2, progress_values: np.ndarray | None = None) -> np.ndarray:
    """Build the token sequence of one trajectory.

    points: (P, 2) ego-frame metres; only the first `num_valid` are tokenized.
    progress_values: (P,) in [-1, 1] when item_number == 3.
    Returns (item_number·P + 3,) int32.
    """
    num_points = points.shape[0]
    bos, eos, pad = token_nums, token_nums + 1, token_nums + 2
    seq = np.full(item_number * num_points + 3, pad, dtype=np.int32)
    items = [tokenize(points[:num_valid, 0], token_nums, xy_max),
             tokenize(points[:num_valid, 1], token_nums, xy_max)]
    if item_number == 3:
        if progress_values is None:
            raise ValueError("item_number 3 needs progress values")
        items.append(tokenize(progress_values[:num_valid], token_nums, 1.0))  # over [-1, 1]
    body = np.stack(items, axis=-1).reshape(-1)
    seq[0] = bos
    seq[1:1 + body.size] = body
    seq[1 + body.size] = eos
    return seq


def sequence_to_points(seq: np.ndarray, *, token_nums: int, xy_max: float,
                       item_number: int = 2) -> tuple[np.ndarray, int]:
    """Decode a token sequence (with or without a leading BOS) to (points (k, 2), k).

    Stops at the first special token (>= token_nums), keeping whole points only.
    """
    seq = np.asarray(seq)
    if seq.size and seq[0] == token_nums:
        seq = seq[1:]
    special = np.nonzero(seq >= token_nums)[0]
    n = int(special[0]) if special.size else seq.size
    n -= n % item_number
    vals = detokenize(seq[:n], token_nums, xy_max).reshape(-1, item_number)
    return vals[:, :2], vals.shape[0]
