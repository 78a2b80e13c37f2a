"""The target heat map fed to the target BEV encoder (SPEC §4.4), vectorised.

Axis legend: B batch, X Y BEV cells (X first: forward).

(B, 2) ego-frame target (metres) → (B, X, Y, 1): zeros with ones on the square of ±r cells around
the target cell. As in the reference's formulas (Python int casts, truncation toward zero):
- target cell = trunc((t − bound_min) / res) per axis;
- r = int(target_range / res) — note 1.4 / 0.1 evaluates to 13.999…, so the defaults give 13;
- training jitter (`add_noise_to_target`, rng 'noise'): the cell moves by
  trunc(u·2T − T) cells per axis, u ~ U[0, 1), T = int(target_noise_threshold / res).
Squares that reach past the border are clipped to the grid.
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
