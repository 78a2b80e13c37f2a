"""The "xla" kernels: XLA's own operations, differentiated by autodiff (GPU, TPU).

Axis legend: B batch, H W spatial, I O input and output channels, C channels (NHWC).

Every function here has a counterpart of the same signature in `cpu.py` that gives the same
result to float rounding; `normalize` and `batch_moments` are also the forward pass of the
CPU BatchNorm and the eval-mode BatchNorm of `models/convs.py`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Padding = tuple[tuple[int, int], tuple[int, int]]


def pointwise_conv(x_bhwi: jax.Array, w_io: jax.Array) -> jax.Array:
    """A 1×1 convolution as a matmul over the channels."""
    return jnp.einsum("bhwi,io->bhwo", x_bhwi, w_io)


def gated_pointwise_conv(x_bhwi: jax.Array, gate_b11i: jax.Array, w_io: jax.Array) -> jax.Array:
    """`pointwise_conv(x · gate, w)`, the gate (B, 1, 1, I) broadcast over H and W: a
    squeeze-excite's channel gate followed by the 1×1 projection."""
    return pointwise_conv(x_bhwi * gate_b11i, w_io)


def conv2d(x_bhwc: jax.Array, w_hwio: jax.Array, stride: int, padding: Padding, dilation: int = 1) -> jax.Array:
    """A convolution (NHWC input, HWIO kernel) with explicit padding and kernel dilation."""
    return jax.lax.conv_general_dilated(x_bhwc, w_hwio, window_strides=(stride, stride), padding=padding,
                                        rhs_dilation=(dilation, dilation),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def depthwise_conv(x_bhwc: jax.Array, w_kkc: jax.Array, stride: int, padding: Padding) -> jax.Array:
    """Depthwise convolution (B, H, W, C) * (kh, kw, C): a grouped convolution, one group per channel."""
    return jax.lax.conv_general_dilated(x_bhwc, w_kkc[:, :, None, :], window_strides=(stride, stride),
                                        padding=padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        feature_group_count=x_bhwc.shape[-1])


def batch_moments(x32: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and biased variance over all axes but the last (two passes)."""
    axes = tuple(range(x32.ndim - 1))
    mean = jnp.mean(x32, axes)
    return mean, jnp.mean(jnp.square(x32 - mean), axes)


def normalize(x32, mean, var, scale, bias, epsilon: float) -> jax.Array:
    return (x32 - mean) * (scale * jax.lax.rsqrt(var + epsilon)) + bias


ACTIVATIONS = {None: lambda y: y, "relu": jax.nn.relu, "swish": lambda y: y * jax.nn.sigmoid(y)}


def batch_norm_train(x32: jax.Array, scale: jax.Array, bias: jax.Array, epsilon: float,
                     activation: str | None = None):
    """Training-mode BatchNorm over all axes but the last, float32, then `activation` (None,
    "relu" or "swish", in float32): (activation(y), mean, biased variance)."""
    mean, var = batch_moments(x32)
    return ACTIVATIONS[activation](normalize(x32, mean, var, scale, bias, epsilon)), mean, var
