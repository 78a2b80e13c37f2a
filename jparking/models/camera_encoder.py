"""Camera encoder: EfficientNet backbone + ASPP head + upsample-concat (docs/design.md §4.1).

Axis legend: B batch (batch × cameras here), H W image, h w = H/8 W/8, C channels, D depth bins.

Per image: backbone → stride-8 (C8) and stride-16 (C16) maps. A head on the stride-16 map:
ASPP (1×1 branch; 3×3 branches dilated at `aspp_rates`; an image-pooling branch; `aspp_channels`
each; concat → 1×1 → BN → ReLU → dropout) → 3×3 conv BN ReLU → 1×1 conv (bias) back to C16; then
×2 bilinear upsample, concat [stride-8 endpoint, upsampled], two 3×3 conv BN ReLU → `out` channels
at h×w. The feature head outputs `bev_channels`; a second identical head (when
`use_depth_distribution`) outputs D depth logits. All convs here pad the PyTorch way.

Parameter names follow the reference's nn.Sequential indices, with each numeric index appended
to the preceding name by "_": torch `cam_encoder.feature_layer_1.0.convs.1.0.weight` ↔ flax
`cam_encoder/feature_layer_1_0/convs_1_0/kernel`, `feature_layer_1.4` ↔ `feature_layer_1_4`,
`feature_layer_2.conv.3` ↔ `feature_layer_2/conv_3` (likewise `depth_layer_*`).

`kernels` ("xla" or "cpu", `jparking.kernels`) is passed to every convolution and BatchNorm.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from jparking.models.convs import Conv2d, resize_bilinear, torch_bn, torch_padding
from jparking.models.efficientnet import EfficientNet


class ASPP(nn.Module):
    """DeepLabV3 atrous spatial pyramid pooling (torchvision layout: `convs_0..4`, `project_0/1`)."""

    channels: int
    rates: tuple[int, ...]
    dropout: float
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x_bhwc: jax.Array, train: bool) -> jax.Array:
        dt, kn, c = self.dtype, self.kernels, self.channels
        conv = lambda name, k=1, rate=1: Conv2d(c, k, padding=torch_padding(k, rate), dilation=rate, dtype=dt,
                                                kernels=kn, name=name)
        branches = [torch_bn(dt, kn, "convs_0_1", "relu")(conv("convs_0_0")(x_bhwc), train)]
        for i, rate in enumerate(self.rates, start=1):
            y = conv(f"convs_{i}_0", 3, rate)(x_bhwc)
            branches.append(torch_bn(dt, kn, f"convs_{i}_1", "relu")(y, train))
        i = len(self.rates) + 1
        pooled = jnp.mean(x_bhwc.astype(jnp.float32), axis=(1, 2), keepdims=True).astype(dt)
        pooled = torch_bn(dt, kn, f"convs_{i}_2", "relu")(conv(f"convs_{i}_1")(pooled), train)
        # bilinear upsampling of a 1×1 map is a broadcast
        branches.append(jnp.broadcast_to(pooled, x_bhwc.shape[:3] + (c,)))
        y = jnp.concatenate(branches, axis=-1)
        y = torch_bn(dt, kn, "project_1", "relu")(conv("project_0")(y), train)
        return nn.Dropout(self.dropout, deterministic=not train)(y)


class CameraEncoder(nn.Module):
    """(B, H, W, 3) images → feature (B, h, w, bev_channels) and depth logits (B, h, w, D) or None.

    Sizes come from ModelConfig (lift_splat.py passes them); no default is repeated here."""

    backbone: str
    width_scale: float
    depth_scale: float
    drop_connect_rate: float
    out_channels: int
    aspp_channels: int
    aspp_rates: tuple[int, ...]
    aspp_dropout: float
    depth_bins: int = 0  # 0: no depth head
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, images_bhwc: jax.Array, train: bool) -> tuple[jax.Array, jax.Array | None]:
        s8, s16 = EfficientNet(self.backbone, self.width_scale, self.depth_scale, self.drop_connect_rate,
                               self.dtype, self.kernels, name="backbone")(images_bhwc, train)
        feat = self._head("feature_layer", s8, s16, self.out_channels, train)
        depth = None
        if self.depth_bins:
            depth = self._head("depth_layer", s8, s16, self.depth_bins, train)
        return feat, depth

    def _head(self, prefix: str, s8, s16, out: int, train: bool):
        dt, kn = self.dtype, self.kernels
        c16 = s16.shape[-1]
        x = ASPP(self.aspp_channels, self.aspp_rates, self.aspp_dropout, dt, kn, name=f"{prefix}_1_0")(s16, train)
        x = Conv2d(self.aspp_channels, 3, padding=torch_padding(3), dtype=dt, kernels=kn, name=f"{prefix}_1_1")(x)
        x = torch_bn(dt, kn, f"{prefix}_1_2", "relu")(x, train)
        x = Conv2d(c16, 1, use_bias=True, dtype=dt, kernels=kn, name=f"{prefix}_1_4")(x)
        return UpsampleConcat(out, dt, kn, name=f"{prefix}_2")(x, s8, train)


class UpsampleConcat(nn.Module):
    """×2 bilinear upsample (half-pixel), concat [skip, upsampled], two 3×3 conv BN ReLU."""

    out_channels: int
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x_bhwc: jax.Array, skip_bhwc: jax.Array, train: bool) -> jax.Array:
        dt, kn = self.dtype, self.kernels
        x = resize_bilinear(x_bhwc, skip_bhwc.shape[1:3])
        x = jnp.concatenate([skip_bhwc.astype(dt), x.astype(dt)], axis=-1)
        for conv, bn in (("conv_0", "conv_1"), ("conv_3", "conv_4")):
            x = Conv2d(self.out_channels, 3, padding=torch_padding(3), dtype=dt, kernels=kn, name=conv)(x)
            x = torch_bn(dt, kn, bn, "relu")(x, train)
        return x
