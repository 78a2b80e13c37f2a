"""Fusion of the target and camera BEV features (docs/design.md §4.5).

Axis legend: B batch, X Y fused cells (X first), C channels (= E, the query width), S = X·Y.

- "query" (`BevQuery`, reference `bev_query`): both maps flattened to S cell tokens of C features,
  each plus the same learned positional embedding (1, S, C); a transformer decoder
  (`tf_query`) with self-attention over the target tokens and cross-attention to the camera tokens.
- "plus": element-wise sum.
- "concat" (`BevConcat`, `bev_concat`): concatenate [target, camera] → 3×3 conv (bias, PyTorch
  padding) 2C → C.

Parameter names: torch `bev_query.pos_embed` (1, S, C) ↔ flax `bev_query/pos_embed` (same
shape); `bev_query.tf_query.layers.N...` ↔ `bev_query/tf_query/layers_N/...` (transformer.py).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from jparking.models.convs import Conv2d, torch_padding
from jparking.models.transformer import TransformerDecoder


class BevQuery(nn.Module):
    """Target-query transformer fusion: (B, X, Y, C) × 2 → (B, X, Y, C)."""

    layers: int
    heads: int
    ff: int
    dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, target_bxyc: jax.Array, camera_bxyc: jax.Array, train: bool) -> jax.Array:
        b, x, y, c = target_bxyc.shape
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, x * y, c), jnp.float32)
        tgt = target_bxyc.reshape(b, x * y, c) + pos.astype(target_bxyc.dtype)
        mem = camera_bxyc.reshape(b, x * y, c) + pos.astype(camera_bxyc.dtype)
        out, _ = TransformerDecoder(self.layers, c, self.heads, self.ff, self.dropout, self.dtype,
                                    name="tf_query")(tgt.astype(self.dtype), mem.astype(self.dtype), None, train)
        return out.reshape(b, x, y, c)


class BevConcat(nn.Module):
    """Concatenation fusion: [target, camera] → 3×3 conv 2C → C."""

    dtype: Any = jnp.float32
    kernels: str = "xla"  # jparking.kernels

    @nn.compact
    def __call__(self, target_bxyc: jax.Array, camera_bxyc: jax.Array, train: bool) -> jax.Array:
        del train
        x = jnp.concatenate([target_bxyc, camera_bxyc], axis=-1)
        return Conv2d(target_bxyc.shape[-1], 3, padding=torch_padding(3), use_bias=True, dtype=self.dtype,
                      kernels=self.kernels, name="conv")(x)


def fuse_plus(target_bxyc: jax.Array, camera_bxyc: jax.Array) -> jax.Array:
    """Element-wise sum fusion."""
    return target_bxyc + camera_bxyc
