"""EfficientNet-B0/B4 truncated at stride 16: the camera backbone (docs/design.md §4.1).

Axis legend: B batch (here batch × cameras), H W image, C channels.

The network is the one of the common PyTorch port (efficientnet_pytorch 0.7.1): stem conv 3×3/2,
then MBConv blocks (1×1 expand, depthwise k×k, squeeze-excite, 1×1 project, identity skip with
drop-connect), swish, BatchNorm eps 1e-3 / momentum 0.01, TF-"same" padding computed *statically*
from the variant's nominal resolution (B0 224, B4 380) carried through the strides. Only the first
five of the seven stages are built (B0: blocks 0–10, B4: blocks 0–21, the reference's truncation);
the stride-8 endpoint is the output of stage 3 and the stride-16 one the output of stage 5.
Drop-connect (training only, rng 'dropout') uses rate·idx/num_blocks over the kept blocks.

`backbone_width_scale` / `backbone_depth_scale` multiply the variant's width and depth
coefficients, giving CPU-sized networks (these cannot load reference weights).

`kernels` ("xla" or "cpu", `jparking.kernels`) is passed to every convolution and BatchNorm.

Parameter names follow the reference (torch `backbone._blocks.N._depthwise_conv.weight` is
flax `backbone/_blocks_N/_depthwise_conv/kernel`; `_conv_stem`, `_bn0`, `_expand_conv`, `_bn0`,
`_depthwise_conv`, `_bn1`, `_se_reduce`, `_se_expand`, `_project_conv`, `_bn2` keep their names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from jparking.models.convs import Conv2d, DepthwiseConv2d, efficientnet_bn, swish, tf_static_padding

# B0's stages: (repeats, kernel, stride, expand ratio, input filters, output filters); SE 0.25.
B0_STAGES = ((1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
             (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320))
KEPT_STAGES = 5  # stages 1-5: stride 16 (B0 blocks 0-10, B4 blocks 0-21)
STRIDE8_STAGE = 3  # the stride-8 endpoint is the output of this stage (1-based)
SE_RATIO = 0.25
STEM_FILTERS = 32
# variant -> (width coefficient, depth coefficient, nominal resolution)
VARIANTS = {"efficientnet-b0": (1.0, 1.0, 224), "efficientnet-b4": (1.4, 1.8, 380)}


def round_filters(filters: int, width: float, divisor: int = 8) -> int:
    """efficientnet_pytorch's channel rounding: nearest multiple of 8, never below 90%."""
    f = filters * width
    new = max(divisor, int(f + divisor / 2) // divisor * divisor)
    if new < 0.9 * f:
        new += divisor
    return int(new)


def round_repeats(repeats: int, depth: float) -> int:
    return int(math.ceil(depth * repeats))


@dataclass(frozen=True)
class BlockSpec:
    """One MBConv block with its nominal input size (for the static padding)."""

    in_ch: int
    out_ch: int
    expand: int
    kernel: int
    stride: int
    se_ch: int
    nominal_hw: tuple[int, int]


def block_specs(backbone: str, width_scale: float = 1.0, depth_scale: float = 1.0):
    """(stem filters, blocks, index of the last block of the stride-8 stage, nominal stem size)."""
    width, depth, res = VARIANTS[backbone]
    width *= width_scale
    depth *= depth_scale
    stem = round_filters(STEM_FILTERS, width)
    size = (math.ceil(res / 2), math.ceil(res / 2))  # after the stride-2 stem
    blocks, s8_last = [], -1
    for stage, (reps, k, s, e, fin, fout) in enumerate(B0_STAGES[:KEPT_STAGES], start=1):
        fin, fout = round_filters(fin, width), round_filters(fout, width)
        for r in range(round_repeats(reps, depth)):
            cin, stride = (fin, s) if r == 0 else (fout, 1)
            blocks.append(BlockSpec(cin, fout, e, k, stride, max(1, int(cin * SE_RATIO)), size))
            size = (math.ceil(size[0] / stride), math.ceil(size[1] / stride))
        if stage == STRIDE8_STAGE:
            s8_last = len(blocks) - 1
    return stem, tuple(blocks), s8_last, (res, res)


class MBConvBlock(nn.Module):
    """Mobile inverted bottleneck with squeeze-excite (efficientnet_pytorch's MBConvBlock)."""

    spec: BlockSpec
    drop_rate: float = 0.0
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x_bhwc: jax.Array, train: bool) -> jax.Array:
        sp, dt, kn = self.spec, self.dtype, self.kernels
        mid = sp.in_ch * sp.expand
        x = x_bhwc
        if sp.expand != 1:
            x = Conv2d(mid, 1, dtype=dt, kernels=kn, name="_expand_conv")(x)
            x = efficientnet_bn(dt, kn, "_bn0", "swish")(x, train)
        pad = tf_static_padding(sp.nominal_hw, sp.kernel, sp.stride)
        x = DepthwiseConv2d(sp.kernel, sp.stride, pad, dtype=dt, kernels=kn, name="_depthwise_conv")(x)
        x = efficientnet_bn(dt, kn, "_bn1", "swish")(x, train)
        # squeeze-excite on the block input's width × 0.25
        s = jnp.mean(x.astype(jnp.float32), axis=(1, 2), keepdims=True).astype(dt)
        s = swish(Conv2d(sp.se_ch, 1, use_bias=True, dtype=dt, kernels=kn, name="_se_reduce")(s))
        s = Conv2d(mid, 1, use_bias=True, dtype=dt, kernels=kn, name="_se_expand")(s)
        x = Conv2d(sp.out_ch, 1, dtype=dt, kernels=kn, name="_project_conv")(x, gate=jax.nn.sigmoid(s))
        x = efficientnet_bn(dt, kn, "_bn2")(x, train)
        if sp.stride == 1 and sp.in_ch == sp.out_ch:
            if train and self.drop_rate > 0:
                keep = 1.0 - self.drop_rate
                u = jax.random.uniform(self.make_rng("dropout"), (x.shape[0], 1, 1, 1))
                x = x / keep * jnp.floor(keep + u).astype(x.dtype)
            x = x + x_bhwc.astype(x.dtype)
        return x


class EfficientNet(nn.Module):
    """Truncated EfficientNet. Returns the stride-8 and stride-16 feature maps (B, H/8, W/8, C8),
    (B, H/16, W/16, C16). Input: (B, H, W, 3) ImageNet-normalised RGB."""

    backbone: str = "efficientnet-b4"
    width_scale: float = 1.0
    depth_scale: float = 1.0
    drop_connect_rate: float = 0.2
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @property
    def specs(self):
        return block_specs(self.backbone, self.width_scale, self.depth_scale)

    @nn.compact
    def __call__(self, images_bhwc: jax.Array, train: bool) -> tuple[jax.Array, jax.Array]:
        stem, blocks, s8_last, nominal = self.specs
        dt, kn = self.dtype, self.kernels
        x = Conv2d(stem, 3, 2, tf_static_padding(nominal, 3, 2), dtype=dt, kernels=kn, name="_conv_stem")(images_bhwc)
        x = efficientnet_bn(dt, kn, "_bn0", "swish")(x, train)
        s8 = None
        for idx, spec in enumerate(blocks):
            rate = self.drop_connect_rate * idx / len(blocks)
            x = MBConvBlock(spec, rate, dt, kn, name=f"_blocks_{idx}")(x, train)
            if idx == s8_last:
                s8 = x
        return s8, x
