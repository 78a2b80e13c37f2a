"""Convolution, normalisation and resize building blocks shared by the camera and BEV networks.

Axis legend: B batch, H W spatial, C channels (NHWC, channels last everywhere).

Padding conventions (docs/design.md §4, "details that decide numerical parity"):
- `torch_padding`: PyTorch's symmetric k//2 (times the dilation) on both sides, used everywhere
  outside EfficientNet. Flax's "SAME" pads stride-2 convs (0, 1) and would not match.
- `tf_static_padding`: EfficientNet's static TF-"same" padding, computed once from the backbone's
  *nominal* resolution carried through the strides, not from the actual input.

Parameter layout (for a PyTorch-checkpoint converter):
- `Conv2d.kernel` is HWIO = torch `weight` (O, I, kh, kw) transposed (2, 3, 1, 0);
  `Conv2d.bias` = torch `bias`.
- `DepthwiseConv2d.kernel` is (kh, kw, 1, C) = torch `weight` (C, 1, kh, kw) transposed (2, 3, 1, 0).
- `BatchNorm`: params `scale`/`bias` = torch `weight`/`bias`; batch_stats `mean`/`var` = torch
  `running_mean`/`running_var` (`num_batches_tracked` has no counterpart).

Kernels: every layer here with a convolution or a training BatchNorm takes `kernels`, "xla" or
"cpu" (`jparking.kernels`, chosen by `model.kernels`), and computes with that set's functions;
both give the same results to float rounding. The parameters do not depend on it.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from jparking.kernels import kernel_set
from jparking.kernels.xla import ACTIVATIONS, Padding, normalize

# He-normal over fan-out, the usual init of conv nets (torchvision ResNet, EfficientNet).
conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def torch_padding(kernel: int, dilation: int = 1) -> Padding:
    """PyTorch `padding=dilation*(k//2)` on both sides of both spatial axes."""
    p = dilation * (kernel - 1) // 2
    return ((p, p), (p, p))


def tf_pad_1d(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TF-"same" padding of one axis of nominal length `size`: the smaller half first."""
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + (kernel - 1) * dilation + 1 - size, 0)
    return (total // 2, total - total // 2)


def tf_static_padding(size: tuple[int, int], kernel: int, stride: int, dilation: int = 1) -> Padding:
    """EfficientNet's static padding for a layer whose nominal input is `size` (H, W)."""
    return (tf_pad_1d(size[0], kernel, stride, dilation), tf_pad_1d(size[1], kernel, stride, dilation))


class Conv2d(nn.Module):
    """A 2-D convolution with explicit padding. 1×1 convolutions run as a matmul (faster on CPU),
    and so do dilated ones whose off-centre taps read only padding (`_only_centre_tap_sees_input`:
    the ASPP's rate-24 and rate-36 branches on B4's 16×16 map)."""

    features: int
    kernel_size: int = 1
    strides: int = 1
    padding: Padding = ((0, 0), (0, 0))
    dilation: int = 1
    use_bias: bool = False
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x_bhwc: jax.Array, gate: jax.Array | None = None) -> jax.Array:
        """`gate` (B, 1, 1, C_in), for a 1×1 convolution only: the convolution of x · gate (the
        kernel set's `gated_pointwise_conv`)."""
        k, s = self.kernel_size, self.strides
        kernel = self.param("kernel", conv_init, (k, k, x_bhwc.shape[-1], self.features), jnp.float32)
        x = x_bhwc.astype(self.dtype)
        w = kernel.astype(self.dtype)
        ops = kernel_set(self.kernels)
        if gate is not None:
            if (k, s, self.padding) != (1, 1, ((0, 0), (0, 0))):
                raise ValueError(f"Conv2d {self.name}: a gate needs a 1×1 stride-1 convolution without padding")
            y = ops.gated_pointwise_conv(x, gate.astype(self.dtype), w[0, 0])
        elif k == 1 and self.padding == ((0, 0), (0, 0)):
            y = ops.pointwise_conv(x[:, ::s, ::s], w[0, 0])
        elif _only_centre_tap_sees_input(k, s, self.padding, self.dilation, x.shape[1:3]):
            y = ops.pointwise_conv(x, w[k // 2, k // 2])
        else:
            y = ops.conv2d(x, w, s, self.padding, self.dilation)
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
            y = y + bias.astype(self.dtype)
        return y


def _only_centre_tap_sees_input(k: int, stride: int, padding: Padding, dilation: int,
                                input_hw: tuple[int, int]) -> bool:
    """True when a stride-1 "same" convolution (odd k, PyTorch padding) is dilated so far that
    every tap but the centre one reads only zero padding: the nearest off-centre tap is
    `dilation` away, at least the map's size. The convolution is then exactly a 1×1 one with
    the centre tap, and the other taps' gradients are exactly zero."""
    return (k > 1 and k % 2 == 1 and stride == 1 and padding == torch_padding(k, dilation)
            and dilation >= max(input_hw))


class DepthwiseConv2d(nn.Module):
    """Depthwise (one filter per channel) convolution, no bias. Kernels "xla": XLA's grouped
    convolution; "cpu": a sum of k·k strided slices of the padded input times per-channel
    weights, with a hand-written backward (jparking/kernels/cpu.py)."""

    kernel_size: int
    strides: int = 1
    padding: Padding = ((0, 0), (0, 0))
    dtype: Any = jnp.float32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x_bhwc: jax.Array) -> jax.Array:
        k, s = self.kernel_size, self.strides
        c = x_bhwc.shape[-1]
        kernel = self.param("kernel", conv_init, (k, k, 1, c), jnp.float32)
        x = x_bhwc.astype(self.dtype)
        w = kernel.astype(self.dtype)
        return kernel_set(self.kernels).depthwise_conv(x, w[:, :, 0, :], s, self.padding)


class BatchNorm(nn.Module):
    """BatchNorm over all axes but the last, with PyTorch semantics.

    `momentum` is in the PyTorch sense: running = (1 − momentum)·running + momentum·batch (flax's
    own BatchNorm uses the complement). As in PyTorch, the running variance is updated with the
    unbiased batch variance and the normalisation uses the biased one. Statistics and the
    normalisation are computed in float32 (the kernel set's `batch_norm_train` in training); the
    output is cast to `dtype`. Under a data-parallel `jit` the mean over the batch axis is the
    global batch mean.

    `activation` ("relu", "swish" or None) is the one that follows the BatchNorm in the network,
    applied in float32 before the cast; inside the kernel so that the "cpu" kernels' backward
    recomputes it instead of keeping its input and output (jparking/kernels/cpu.py).
    """

    momentum: float = 0.1
    epsilon: float = 1e-5
    dtype: Any = jnp.float32
    kernels: str = "xla"
    activation: str | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        x32 = x.astype(jnp.float32)
        if not train:
            y = normalize(x32, ra_mean.value, ra_var.value, scale, bias, self.epsilon)
            return ACTIVATIONS[self.activation](y).astype(self.dtype)
        y, mean, var = kernel_set(self.kernels).batch_norm_train(x32, scale, bias, self.epsilon, self.activation)
        if not self.is_initializing():
            n = math.prod(x.shape[:-1])
            unbiased = var * (n / max(n - 1, 1))
            ra_mean.value = (1 - self.momentum) * ra_mean.value + self.momentum * mean
            ra_var.value = (1 - self.momentum) * ra_var.value + self.momentum * unbiased
        return y.astype(self.dtype)


def efficientnet_bn(dtype: Any, kernels: str, name: str, activation: str | None = None) -> BatchNorm:
    """EfficientNet's BatchNorm: eps 1e-3, PyTorch momentum 0.01 (flax momentum 0.99)."""
    return BatchNorm(momentum=0.01, epsilon=1e-3, dtype=dtype, kernels=kernels, activation=activation, name=name)


def torch_bn(dtype: Any, kernels: str, name: str, activation: str | None = None) -> BatchNorm:
    """Every other BatchNorm: eps 1e-5, PyTorch momentum 0.1 (flax momentum 0.9)."""
    return BatchNorm(momentum=0.1, epsilon=1e-5, dtype=dtype, kernels=kernels, activation=activation, name=name)


def _bilinear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PyTorch `align_corners=False` source taps: half-pixel centres, negative sources clamped."""
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    src = np.maximum(src, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int32), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w1 = (src - i0).astype(np.float32)
    return i0, i1, w1


def resize_bilinear(x_bhwc: jax.Array, size: Sequence[int]) -> jax.Array:
    """Bilinear resize with half-pixel centres and edge clamping (PyTorch align_corners=False)."""
    h, w = x_bhwc.shape[1:3]
    out = x_bhwc
    if (h, w) == tuple(size):
        return out
    for axis, n_in, n_out in ((1, h, size[0]), (2, w, size[1])):
        if n_in == n_out:
            continue
        i0, i1, w1 = _bilinear_taps(n_in, n_out)
        shape = [1] * out.ndim
        shape[axis] = n_out
        w1 = jnp.asarray(w1, out.dtype).reshape(shape)
        out = jnp.take(out, i0, axis=axis) * (1 - w1) + jnp.take(out, i1, axis=axis) * w1
    return out


def swish(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(x)
