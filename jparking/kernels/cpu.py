"""The "cpu" kernels: the forward passes of `xla.py` (or an equivalent one) with hand-written
backward passes (`jax.custom_vjp`) tuned for XLA's CPU backend, where autodiff of XLA's own
operations is several times slower (measurements: benchmarks/README.md).

Axis legend: B batch, H W spatial, I O input and output channels, C channels (NHWC).

Each function has the signature of its namesake in `xla.py` and gives the same result and
gradients to float rounding (tests/kernels/test_cpu_kernels.py).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jparking.kernels import xla
from jparking.kernels.xla import Padding


@jax.custom_vjp
def pointwise_conv(x_bhwi: jax.Array, w_io: jax.Array) -> jax.Array:
    """A 1×1 convolution as a matmul over the channels, with a hand-written backward: the same
    two matmuls autodiff would make, but with the kernel gradient written as Σ_n x[n, i]·g[n, o]
    over the flattened B·H·W positions. From autodiff's form XLA on CPU wrote the output gradient
    transposed, (o, B·H·W), inside the BatchNorm-backward fusion that produces it, which made
    that fusion ≈ 8× slower per element; this form gives the same numbers and made an
    EfficientNet block's gradient 25-35% faster."""
    return xla.pointwise_conv(x_bhwi, w_io)


def _pointwise_fwd(x_bhwi, w_io):
    return pointwise_conv(x_bhwi, w_io), (x_bhwi, w_io)


def _pointwise_bwd(res, g_bhwo):
    x, w = res
    gx = jnp.einsum("bhwo,io->bhwi", g_bhwo, w)
    gw = jnp.einsum("ni,no->io", x.reshape(-1, w.shape[0]), g_bhwo.reshape(-1, w.shape[1]))
    return gx, gw


pointwise_conv.defvjp(_pointwise_fwd, _pointwise_bwd)


@jax.custom_vjp
def gated_pointwise_conv(x_bhwi: jax.Array, gate_b11i: jax.Array, w_io: jax.Array) -> jax.Array:
    """`pointwise_conv(x · gate, w)` whose backward never forms x · gate: the kernel gradient
    is Σ_b gate[b, i]·(Σ_hw x[b, hw, i]·g[b, hw, o]), a batched matmul. Autodiff keeps x · gate
    for the kernel gradient beside x itself (needed for the gate's gradient): one
    activation-sized array more per MBConv block, alive from the forward pass to the backward."""
    return xla.gated_pointwise_conv(x_bhwi, gate_b11i, w_io)


def _gated_pointwise_fwd(x_bhwi, gate_b11i, w_io):
    return gated_pointwise_conv(x_bhwi, gate_b11i, w_io), (x_bhwi, gate_b11i, w_io)


def _gated_pointwise_bwd(res, g_bhwo):
    x, gate, w = res
    b, i, o = x.shape[0], w.shape[0], w.shape[1]
    g_gated = jnp.einsum("bhwo,io->bhwi", g_bhwo, w)  # the gradient of x · gate
    per_sample = jnp.einsum("bni,bno->bio", x.reshape(b, -1, i), g_bhwo.reshape(b, -1, o),
                            preferred_element_type=jnp.float32)
    gw = jnp.einsum("bio,bi->io", per_sample, gate.reshape(b, i).astype(jnp.float32)).astype(w.dtype)
    g_gate = jnp.sum(g_gated * x, axis=(1, 2), keepdims=True, dtype=jnp.float32).astype(gate.dtype)
    return g_gated * gate, g_gate, gw


gated_pointwise_conv.defvjp(_gated_pointwise_fwd, _gated_pointwise_bwd)


def conv2d(x_bhwc: jax.Array, w_hwio: jax.Array, stride: int, padding: Padding, dilation: int = 1) -> jax.Array:
    """`conv2d_tap_grad` where it applies (stride 1 or no dilation), XLA's convolution otherwise
    (strided dilated convolutions: none is used)."""
    if stride == 1 or dilation == 1:
        return conv2d_tap_grad(x_bhwc, w_hwio, stride, padding, dilation)
    return xla.conv2d(x_bhwc, w_hwio, stride, padding, dilation)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv2d_tap_grad(x_bhwc: jax.Array, w_hwio: jax.Array, stride: int, padding: Padding,
                    dilation: int = 1) -> jax.Array:
    """A convolution (NHWC, HWIO) whose backward is hand-written for XLA on CPU. The forward is
    XLA's convolution.

    - Kernel gradient: one matmul per tap, Σ_n x_tap[n, i]·g[n, o] over the B·H·W output
      positions. XLA's own was 1.2-2.2× slower for stride-1 3×3 convolutions (ResNet layers, camera
      head) and, for strided ones, grew much faster than the batch (the BEV encoders' 7×7/2 conv
      on 256²×64: 0.30 s at batch 1 but 4.7 s at batch 4).
    - Input gradient: XLA's own for stride 1 (a stride-1 convolution with the flipped kernel);
      for strided convolutions split by output phase (`_strided_transpose`), since XLA dilates
      the output gradient instead. Strided dilated convolutions are not supported (`conv2d`
      leaves them to XLA).
    """
    return xla.conv2d(x_bhwc, w_hwio, stride, padding, dilation)


def _conv2d_tap_grad_fwd(x_bhwc, w_hwio, stride, padding, dilation):
    return xla.conv2d(x_bhwc, w_hwio, stride, padding, dilation), (x_bhwc, w_hwio)


def _tap_kernel_grad(xp_bhwc: jax.Array, g_bhwo: jax.Array, kernel_hw: tuple[int, int], stride: int,
                     dilation: int) -> jax.Array:
    """Σ_n xp_tap[n, i]·g[n, o] over the B·H·W output positions for every tap: (kh, kw, I, O).

    Each tap's window of the padded input is a copy (the matmul needs it contiguous), so the
    taps run in a loop (`lax.scan`, one per phase of the stride: the window of tap (i, j) is a
    plain slice of phase (i·d mod s, j·d mod s) of the input) and one window is alive at a time.
    Unrolled, XLA cut every window as soon as the forward pass had made the input and kept them
    all until the output gradient came: the B4 step at batch 4 held 49 windows of its BEV
    encoder's 7×7/2 conv (0.82 GB) and ≈ 0.6 GB of the 3×3 convolutions' at its peak."""
    (kh, kw), s, d = kernel_hw, stride, dilation
    b, ho, wo, co = g_bhwo.shape
    ci = xp_bhwc.shape[-1]
    g = g_bhwo.reshape(-1, co)
    grads = {}
    for a in range(s):
        for a2 in range(s):
            taps = [(i, j) for i in range(kh) for j in range(kw) if (i * d) % s == a and (j * d) % s == a2]
            if not taps:
                continue
            phase = xp_bhwc[:, a::s, a2::s] if s > 1 else xp_bhwc
            offsets = jnp.asarray([((i * d) // s, (j * d) // s) for i, j in taps], jnp.int32)

            def tap(_, off, phase=phase):
                x_tap = jax.lax.dynamic_slice(phase, (0, off[0], off[1], 0), (b, ho, wo, ci))
                return None, jnp.einsum("ni,no->io", x_tap.reshape(-1, ci), g, preferred_element_type=jnp.float32)

            _, per_tap = jax.lax.scan(tap, None, offsets)
            grads.update({ij: per_tap[t] for t, ij in enumerate(taps)})
    return jnp.stack([grads[(i, j)] for i in range(kh) for j in range(kw)]).reshape(kh, kw, ci, co)


def _conv2d_tap_grad_bwd(stride, padding, dilation, res, g_bhwo):
    x, w = res
    s, d = stride, dilation
    xp = jnp.pad(x, ((0, 0), *padding, (0, 0)))
    kh, kw, ci, co = w.shape
    gw = _tap_kernel_grad(xp, g_bhwo, (kh, kw), s, d).astype(w.dtype)
    if s == 1:
        transpose = jax.linear_transpose(lambda a: xla.conv2d(a, w, 1, padding, d), x)
        return transpose(g_bhwo)[0], gw
    # phase (a, a2) correlates g with w[a::s, a2::s] flipped, in and out channels swapped
    gx = _strided_transpose(g_bhwo, (kh, kw), s, padding, x.shape[1:3],
                            lambda gp, a, a2: xla.conv2d(gp, w[a::s, a2::s][::-1, ::-1].swapaxes(2, 3), 1,
                                                         ((0, 0), (0, 0))))
    return gx.astype(x.dtype), gw


conv2d_tap_grad.defvjp(_conv2d_tap_grad_fwd, _conv2d_tap_grad_bwd)


def _depthwise_forward(x_bhwc: jax.Array, w_kkc: jax.Array, stride: int, padding: Padding) -> jax.Array:
    """Depthwise convolution as a sum of shifted strided slices (a loop over the kh·kw taps)."""
    (pt, pb), (pl, pr) = padding
    x = jnp.pad(x_bhwc, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    kh, kw = w_kkc.shape[:2]
    b, hp, wp, c = x.shape
    ho = (hp - kh) // stride + 1
    wo = (wp - kw) // stride + 1
    out = None
    for i in range(kh):
        for j in range(kw):
            tap = jax.lax.slice(x, (0, i, j, 0), (b, i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, c),
                                (1, stride, stride, 1))
            term = tap * w_kkc[i, j]
            out = term if out is None else out + term
    return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def depthwise_conv(x_bhwc: jax.Array, w_kkc: jax.Array, stride: int, padding: Padding) -> jax.Array:
    """Depthwise convolution (B, H, W, C) * (k, k, C) as a sum of k·k shifted strided slices
    (XLA's grouped convolution is ~10× slower on CPU).

    Its gradient is hand-written (`_depthwise_bwd`): differentiating the slice sum directly makes
    XLA on CPU store every tap's slice in the forward pass and reduce each one separately over
    B·H·W, ≈ 3-5× slower than the forward and backward below.
    """
    return _depthwise_forward(x_bhwc, w_kkc, stride, padding)


def _depthwise_fwd(x_bhwc, w_kkc, stride, padding):
    return _depthwise_forward(x_bhwc, w_kkc, stride, padding), (x_bhwc, w_kkc)


def _strided_transpose(g_bhwc: jax.Array, kernel_hw: tuple[int, int], stride: int, padding: Padding,
                       input_hw: tuple[int, int], phase_conv) -> jax.Array:
    """Gradient w.r.t. the (unpadded, H×W) input of a stride-s correlation with a kh×kw kernel:
    the transposed convolution as one stride-1 convolution per output phase (rows ≡ a, columns
    ≡ a' mod s) with the sub-kernel w[a::s, a'::s] flipped, so no multiply lands on an inserted
    zero (XLA's CPU transposed convolution dilates the input instead: 2-4× slower here).
    `phase_conv(g_padded, a, a2)` runs phase (a, a2)'s valid stride-1 convolution."""
    (kh, kw), s = kernel_hw, stride
    (pt, pb), (pl, pr) = padding
    hp, wp = input_hw[0] + pt + pb, input_hw[1] + pl + pr
    ph, pw = -(-hp // s), -(-wp // s)  # rows / columns per phase
    ho, wo = g_bhwc.shape[1:3]
    phases = []
    for a in range(s):
        row = []
        for a2 in range(s):
            ka, kb = len(range(a, kh, s)), len(range(a2, kw, s))
            assert ka and kb, "stride larger than the kernel"
            g = jnp.pad(g_bhwc, ((0, 0), (ka - 1, max(ph - ho, 0)), (kb - 1, max(pw - wo, 0)), (0, 0)))
            row.append(phase_conv(g, a, a2)[:, :ph, :pw])
        phases.append(jnp.stack(row, axis=3))  # (B, ph, pw, s, C)
    if s == 1:
        padded = phases[0][:, :, :, 0]
    else:
        b, c = phases[0].shape[0], phases[0].shape[-1]
        padded = jnp.stack(phases, axis=2).reshape(b, ph * s, pw * s, c)  # phases interleaved
    return padded[:, pt:pt + input_hw[0], pl:pl + input_hw[1]]


def _depthwise_weight_grad(xp_bhwc: jax.Array, g_bhwc: jax.Array, k: int, stride: int) -> jax.Array:
    """Σ_{b,h,w} xp[b, h·s+i, w·s+j, c] · g[b, h, w, c] for every tap (i, j).

    XLA's CPU reductions over B·H·W are slow and its elementwise loops are not, so this is a scan
    over blocks of up to 16 output rows whose body adds, for each tap, the block's row products
    into a (W, C) partial sum (k·k separate carries: a stacked carry was 2-5× slower, as were
    smaller blocks); the partial sums are reduced over W at the end.
    """
    s = stride
    b, ho, wo, c = g_bhwc.shape
    rows = min(16, ho)
    blocks = -(-ho // rows)
    extra = blocks * rows - ho  # zero rows of g contribute nothing
    g_all = jnp.pad(g_bhwc, ((0, 0), (0, extra), (0, 0), (0, 0)))
    need = (blocks * rows - 1) * s + k  # padded-input rows the last block reads
    xp_all = jnp.pad(xp_bhwc, ((0, 0), (0, max(need - xp_bhwc.shape[1], 0)), (0, 0), (0, 0)))

    def body(acc, idx):
        bi, r0 = idx // blocks, (idx % blocks) * rows
        g = jax.lax.dynamic_slice(g_all, (bi, r0, 0, 0), (1, rows, wo, c))[0].astype(jnp.float32)
        x = jax.lax.dynamic_slice(xp_all, (bi, r0 * s, 0, 0), (1, (rows - 1) * s + k, xp_all.shape[2], c))[0]
        new = []
        for t, part in enumerate(acc):
            i, j = divmod(t, k)
            for r in range(rows):
                xs = jax.lax.slice(x, (r * s + i, j, 0), (r * s + i + 1, j + (wo - 1) * s + 1, c), (1, s, 1))[0]
                part = part + xs.astype(jnp.float32) * g[r]
            new.append(part)
        return tuple(new), None

    init = tuple(jnp.zeros((wo, c), jnp.float32) for _ in range(k * k))
    acc, _ = jax.lax.scan(body, init, jnp.arange(b * blocks))
    return jnp.stack([part.sum(axis=0) for part in acc]).reshape(k, k, c)


def _depthwise_bwd(stride, padding, res, g_bhwc):
    x, w = res
    xp = jnp.pad(x, ((0, 0), *padding, (0, 0)))
    gw = _depthwise_weight_grad(xp, g_bhwc, w.shape[0], stride).astype(w.dtype)
    s = stride
    gx = _strided_transpose(g_bhwc, w.shape[:2], s, padding, x.shape[1:3],
                            lambda g, a, a2: _depthwise_forward(g, w[a::s, a2::s][::-1, ::-1], 1, ((0, 0), (0, 0))))
    return gx.astype(x.dtype), gw


depthwise_conv.defvjp(_depthwise_fwd, _depthwise_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def batch_norm_train(x32: jax.Array, scale: jax.Array, bias: jax.Array, epsilon: float,
                     activation: str | None = None):
    """Training-mode BatchNorm over all axes but the last, float32, then `activation` (None,
    "relu" or "swish"): returns (activation(y), mean, biased variance).

    Its backward is the textbook one, two reductions (Σg, Σg·(x − mean)) and one elementwise
    pass; autodiff of the two-pass variance made XLA on CPU do several more passes over the
    activations (an EfficientNet block's gradient: 12–16% faster this way). It keeps only the
    input and the per-channel statistics for the backward and recomputes x − mean, y and the
    activation's derivative there, inside that elementwise pass: autodiff would keep x − mean,
    y and swish's sigmoid as well, three more activation-sized arrays per BatchNorm, which made
    most of a B4 training step's peak memory (benchmarks/README.md)."""
    return xla.batch_norm_train(x32, scale, bias, epsilon, activation)


def _batch_norm_fwd(x32, scale, bias, epsilon, activation):
    out, mean, var = batch_norm_train(x32, scale, bias, epsilon, activation)
    return (out, mean, var), (x32, mean, jax.lax.rsqrt(var + epsilon), scale, bias)


def _batch_norm_bwd(epsilon, activation, res, cts):
    x32, mean, rstd, scale, bias = res
    g, g_mean, g_var = cts
    axes = tuple(range(x32.ndim - 1))
    n = math.prod(x32.shape[:-1])
    # Every activation-sized term is written as x·(per-channel) + (per-channel) inside an
    # expression of the cotangent g, never as a standalone x − mean or x̂: XLA would merge the
    # standalone form with the forward pass's own x − mean (common-subexpression elimination;
    # XLA on CPU removes optimization barriers before that pass), or compute it right after the
    # forward pass since it needs nothing else, and keep it until here either way.
    a = scale * rstd  # y = x·a + b
    if activation is not None:  # through the activation first: g ← g · act'(y)
        y = x32 * a + (bias - mean * a)
        if activation == "relu":
            g = jnp.where(y > 0, g, 0.0)
        else:  # swish: d/dy y·σ(y) = σ(y)·(1 + y·(1 − σ(y)))
            sig = jax.nn.sigmoid(y)
            g = g * (sig * (1 + y * (1 - sig)))
    g_bias = jnp.sum(g, axes)
    g_scale = (jnp.sum(g * x32, axes) - mean * g_bias) * rstd  # Σ g·x̂
    # through y: a·(g − Σg/n − x̂·Σg·x̂/n); then through the mean and variance outputs themselves
    # (the running statistics use them; their cotangents are zero in training, but the function
    # stays exact): Σ/n and 2(x − mean)/n
    k = a * rstd * g_scale / n - 2 * g_var / n  # the coefficient of x − mean
    gx = a * g - x32 * k + (mean * k - a * g_bias / n + g_mean / n)
    return gx, g_scale, g_bias


batch_norm_train.defvjp(_batch_norm_fwd, _batch_norm_bwd)
