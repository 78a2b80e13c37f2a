"""The convolution and BatchNorm kernels of the layers in `models/convs.py`, chosen by one
config field, `model.kernels`:

- "xla" (`xla.py`): XLA's own operations (lax convolutions, jnp BatchNorm), differentiated by
  autodiff. For GPU and TPU, where XLA's kernels are the tuned ones.
- "cpu" (`cpu.py`): the same functions with hand-written backward passes (and a shifted-slice
  depthwise convolution) for XLA's CPU backend, where autodiff of XLA's own is several times
  slower (benchmarks/README.md).
- "auto": "cpu" on the CPU backend with one device in the process, "xla" otherwise (any other
  backend, or several CPU devices in one process; see `resolve`). `resolve` turns it into one of the two;
  a training run does that once, before it writes its config.yaml, so the file records the
  kernels the run used.

Both sets give the same outputs and gradients to float rounding (tests/kernels/). The layers
take the resolved name as a module attribute and look their functions up with `kernel_set`;
nothing below a model's top level asks which backend it runs on.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable

import jax

from jparking.kernels import cpu, xla

if TYPE_CHECKING:
    from jparking.config import Config


@dataclasses.dataclass(frozen=True)
class KernelSet:
    """The functions a set provides (signatures and shapes: `xla.py`)."""

    pointwise_conv: Callable  # (x (B, H, W, I), w (I, O)) -> (B, H, W, O)
    gated_pointwise_conv: Callable  # (x (B, H, W, I), gate (B, 1, 1, I), w (I, O)) -> (B, H, W, O)
    conv2d: Callable  # (x NHWC, w HWIO, stride, padding, dilation) -> NHWC
    depthwise_conv: Callable  # (x (B, H, W, C), w (kh, kw, C), stride, padding) -> (B, H', W', C)
    batch_norm_train: Callable  # (x float32, scale, bias, epsilon, activation) -> (act(y), mean, biased var)


KERNEL_SETS: dict[str, KernelSet] = {
    "xla": KernelSet(xla.pointwise_conv, xla.gated_pointwise_conv, xla.conv2d, xla.depthwise_conv,
                     xla.batch_norm_train),
    "cpu": KernelSet(cpu.pointwise_conv, cpu.gated_pointwise_conv, cpu.conv2d, cpu.depthwise_conv,
                     cpu.batch_norm_train),
}


def kernel_set(kernels: str) -> KernelSet:
    """The functions of a resolved kernels name ("xla" or "cpu")."""
    if kernels not in KERNEL_SETS:
        raise ValueError(f"kernels = {kernels!r}: expected one of {list(KERNEL_SETS)} "
                         "(a config's 'auto' is resolved by jparking.kernels.resolve first)")
    return KERNEL_SETS[kernels]


def resolve(kernels: str) -> str:
    """"auto" -> "cpu" on the CPU backend with one local device, "xla" otherwise; "xla" and
    "cpu" unchanged.

    Several CPU devices in one process (`--xla_force_host_platform_device_count`) take "xla":
    the hand-written backward passes reduce over the batch inside loops, and a batch sharded
    over the devices puts an all-reduce in each loop; XLA's CPU runtime ran two such loops in
    different orders on different devices, and the first step of the tiny config on 4 devices
    and 2 cores aborted at a 40-s collective time-out in 2 of 4 runs (0 of 4 with "xla", jax
    0.10.2). Asks JAX for its backend, which initialises it: in a multi-process run call this
    after `jax.distributed.initialize`."""
    if kernels == "auto":
        return "cpu" if jax.default_backend() == "cpu" and jax.local_device_count() == 1 else "xla"
    kernel_set(kernels)  # a bad name fails here, with the names it could be
    return kernels


def resolve_config(cfg: Config) -> Config:
    """`cfg` with `model.kernels` resolved (`resolve`): the config a run writes and trains."""
    kernels = resolve(cfg.model.kernels)
    if kernels == cfg.model.kernels:
        return cfg
    return cfg.replace(model=dataclasses.replace(cfg.model, kernels=kernels))
