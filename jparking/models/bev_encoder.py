"""BEV encoder: bilinear resize + ResNet-18 stem and layers 1–3 (docs/design.md §4.4).

Axis legend: B batch, X Y BEV cells (X first), C channels.

(B, X, Y, C_in) → resize to `size`×`size` (PyTorch bilinear, half-pixel) → 7×7/2 conv (no bias)
→ BN → ReLU → 3×3/2 max-pool (pad 1) → layers 1–3 of two BasicBlocks each (the first block of
layers 2, 3 strides 2 with a 1×1/2 conv + BN shortcut) → (B, size/16, size/16, channels[-1]).
All convs and the pool pad the PyTorch way (symmetric). The reference also builds layer 4 and
never runs it; it is not built here.

Parameter names are torchvision's with numeric indices appended by "_": torch
`image_res_encoder.layer1.0.conv1.weight` ↔ flax `image_res_encoder/layer1_0/conv1/kernel`,
`layer2.0.downsample.0` ↔ `layer2_0/downsample_0`, `downsample.1` ↔ `downsample_1`;
`conv1`, `bn1` of the stem keep their names.

`kernels` ("xla" or "cpu", `jparking.kernels`) is passed to every convolution and BatchNorm.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from jparking.models.convs import Conv2d, resize_bilinear, torch_bn, torch_padding


class BasicBlock(nn.Module):
    """ResNet basic block: 3×3 conv BN ReLU, 3×3 conv BN, + shortcut, ReLU."""

    channels: int
    strides: int = 1
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        dt, kn, c = self.dtype, self.kernels, self.channels
        y = Conv2d(c, 3, self.strides, torch_padding(3), dtype=dt, kernels=kn, name="conv1")(x)
        y = torch_bn(dt, kn, "bn1", "relu")(y, train)
        y = Conv2d(c, 3, 1, torch_padding(3), dtype=dt, kernels=kn, name="conv2")(y)
        y = torch_bn(dt, kn, "bn2")(y, train)
        if self.strides != 1 or x.shape[-1] != c:
            shortcut = Conv2d(c, 1, self.strides, dtype=dt, kernels=kn, name="downsample_0")(x)
            x = torch_bn(dt, kn, "downsample_1")(shortcut, train)
        return nn.relu(y + x.astype(y.dtype))


class BevEncoder(nn.Module):
    """(B, X, Y, C_in) → (B, size/16, size/16, channels[-1]); sizes from ModelConfig
    (bev_encoder_size, bev_encoder_channels)."""

    size: int
    channels: tuple[int, int, int]
    blocks_per_layer: int = 2
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, bev_bxyc: jax.Array, train: bool) -> jax.Array:
        dt, kn = self.dtype, self.kernels
        x = resize_bilinear(bev_bxyc.astype(dt), (self.size, self.size))
        x = Conv2d(self.channels[0], 7, 2, torch_padding(7), dtype=dt, kernels=kn, name="conv1")(x)
        x = torch_bn(dt, kn, "bn1", "relu")(x, train)
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for layer, c in enumerate(self.channels, start=1):
            for i in range(self.blocks_per_layer):
                stride = 2 if (layer > 1 and i == 0) else 1
                x = BasicBlock(c, stride, dt, kn, name=f"layer{layer}_{i}")(x, train)
        return x
