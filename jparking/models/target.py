"""The target heat map fed to the target BEV encoder (docs/design.md §4.4), vectorised.

Axis legend: B batch, X Y BEV cells (X first: forward).

(B, 2) ego-frame target (metres) → (B, X, Y, 1): zeros with ones on the square of ±r cells around
the target cell. As in the reference's formulas (Python int casts, truncation toward zero):
- target cell = trunc((t − bound_min) / res) per axis;
- r = int(target_range / res) — note 1.4 / 0.1 evaluates to 13.999…, so the defaults give 13;
- training jitter (`add_noise_to_target`, rng 'noise'): the cell moves by
  trunc(u·2T − T) cells per axis, u ~ U[0, 1), T = int(target_noise_threshold / res).
Squares that reach past the border are clipped to the grid.

`drop_targets` (training, `model.target_dropout`, jparking's) zeroes the whole map of a sample
with that probability: the sample's plan must then come from the images.

`target_shape: square_coverage` (jparking's option) draws the same square without rounding the
target to its cell: each cell holds the share of its area inside the square of half-side
(r + ½)·res centred on the target point itself, the product of its overlaps along x and y, so
cells inside are 1, cells outside 0 and the border cells say where in its cell the target
lies. The reference's map tells a target only to the cell (0.4 m on the quickstart's grid,
0.1 m on the reference's). The training jitter moves the target point by trunc(u·2T − T)·res.

`target_shape: oriented` (jparking's option, not the reference's) takes a (B, 3) target
(x, y, parked heading) and marks the cells whose centres lie in the rectangle a car parked there
covers: from −target_range to +target_length along the heading, ±target_range across it; the
training jitter then moves the target point by the same trunc(u·2T − T) cells per axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jparking.config import ModelConfig


def target_cells(target_b2: jax.Array, model: ModelConfig) -> jax.Array:
    """(B, 2) metres → (B, 2) int32 cell indices (x, y), unclipped."""
    lo = jnp.array([model.bev_x_bound[0], model.bev_y_bound[0]], jnp.float32)
    res = jnp.array([model.bev_x_bound[2], model.bev_y_bound[2]], jnp.float32)
    return jnp.trunc((target_b2.astype(jnp.float32) - lo) / res).astype(jnp.int32)


def target_heatmap(target_b2: jax.Array, model: ModelConfig, noise_rng: jax.Array | None = None) -> jax.Array:
    """The (B, X, Y, 1) float32 target map; `noise_rng` jitters the target cell (training)."""
    if model.target_shape == "oriented":
        return oriented_heatmap(target_b2, model, noise_rng)
    if model.target_shape == "square_coverage":
        return coverage_heatmap(target_b2, model, noise_rng)
    nx, ny, _ = model.bev_shape
    cells = target_cells(target_b2, model)
    if noise_rng is not None:
        t = int(model.target_noise_threshold / model.bev_x_bound[2])
        u = jax.random.uniform(noise_rng, cells.shape)
        cells = cells + jnp.trunc(u * 2 * t - t).astype(jnp.int32)
    r = int(model.target_range / model.bev_x_bound[2])
    xs = jnp.arange(nx, dtype=jnp.int32)
    ys = jnp.arange(ny, dtype=jnp.int32)
    in_x = jnp.abs(xs[None, :] - cells[:, 0:1]) <= r  # (B, X)
    in_y = jnp.abs(ys[None, :] - cells[:, 1:2]) <= r  # (B, Y)
    return (in_x[:, :, None] & in_y[:, None, :]).astype(jnp.float32)[..., None]


def _jittered_point(target: jax.Array, model: ModelConfig, noise_rng: jax.Array | None) -> jax.Array:
    """The target point (B, 2) metres, moved by trunc(u·2T − T) cells per axis when `noise_rng`
    is given (training)."""
    res_x, res_y = model.bev_x_bound[2], model.bev_y_bound[2]
    xy = target[:, :2].astype(jnp.float32)
    if noise_rng is None:
        return xy
    t = int(model.target_noise_threshold / res_x)
    u = jax.random.uniform(noise_rng, xy.shape)
    return xy + jnp.trunc(u * 2 * t - t) * jnp.array([res_x, res_y], jnp.float32)


def oriented_heatmap(target_b3: jax.Array, model: ModelConfig, noise_rng: jax.Array | None = None) -> jax.Array:
    """(B, 3) target (x, y metres, heading rad) -> (B, X, Y, 1): ones on the parked car's rectangle."""
    if target_b3.shape[-1] != 3:
        raise ValueError(f"model.target_shape 'oriented' needs targets (B, 3) = x, y, heading; got {target_b3.shape}")
    nx, ny, _ = model.bev_shape
    res_x, res_y = model.bev_x_bound[2], model.bev_y_bound[2]
    xy = _jittered_point(target_b3, model, noise_rng)
    cx = model.bev_x_bound[0] + (jnp.arange(nx, dtype=jnp.float32) + 0.5) * res_x  # (X,)
    cy = model.bev_y_bound[0] + (jnp.arange(ny, dtype=jnp.float32) + 0.5) * res_y  # (Y,)
    dx = cx[None, :, None] - xy[:, 0, None, None]  # (B, X, 1)
    dy = cy[None, None, :] - xy[:, 1, None, None]  # (B, 1, Y)
    c = jnp.cos(target_b3[:, 2])[:, None, None]
    s = jnp.sin(target_b3[:, 2])[:, None, None]
    along = dx * c + dy * s
    across = -dx * s + dy * c
    inside = (along >= -model.target_range) & (along <= model.target_length) & (jnp.abs(across) <= model.target_range)
    return inside.astype(jnp.float32)[..., None]


def _cell_overlap(centre_b: jax.Array, half: float, lo: float, res: float, n: int) -> jax.Array:
    """(B,) interval centres → (B, n): the share of each cell [lo + i·res, lo + (i+1)·res] inside
    [centre − half, centre + half]."""
    edges = lo + res * jnp.arange(n, dtype=jnp.float32)
    inside = jnp.minimum(edges[None, :] + res, centre_b[:, None] + half) - jnp.maximum(edges[None, :], centre_b[:, None] - half)
    return jnp.clip(inside / res, 0.0, 1.0)


def coverage_heatmap(target_b2: jax.Array, model: ModelConfig, noise_rng: jax.Array | None = None) -> jax.Array:
    """`target_shape: square_coverage`: the (B, X, Y, 1) share of each cell's area inside the
    square of half-side (r + ½)·res around the target point (module docstring)."""
    nx, ny, _ = model.bev_shape
    res_x, res_y = model.bev_x_bound[2], model.bev_y_bound[2]
    point = _jittered_point(target_b2, model, noise_rng)
    r = int(model.target_range / res_x)
    over_x = _cell_overlap(point[:, 0], (r + 0.5) * res_x, model.bev_x_bound[0], res_x, nx)
    over_y = _cell_overlap(point[:, 1], (r + 0.5) * res_y, model.bev_y_bound[0], res_y, ny)
    return (over_x[:, :, None] * over_y[:, None, :])[..., None]


def drop_targets(heat_bxy1: jax.Array, rate: float, rng: jax.Array) -> jax.Array:
    """`heat_bxy1` with each sample's map, independently with probability `rate`, all zeros."""
    keep = jax.random.bernoulli(rng, 1.0 - rate, (heat_bxy1.shape[0],))
    return heat_bxy1 * keep[:, None, None, None].astype(heat_bxy1.dtype)
