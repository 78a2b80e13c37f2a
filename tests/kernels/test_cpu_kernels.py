"""The "cpu" kernels against the "xla" ones (values and gradients to float rounding), and the
`model.kernels` switch: the same network either way, "auto" resolved once per run."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from jparking.config import load_config, save_config
from jparking.kernels import KERNEL_SETS, cpu, kernel_set, resolve, resolve_config, xla


@pytest.fixture(autouse=True)
def full_precision():
    """float32 products on every backend (GPUs default to TF32 convolutions and matmuls)."""
    with jax.default_matmul_precision("float32"):
        yield


def _check_vjp(f_cpu, f_xla, args, rng, rtol=1e-5, atol=1e-4):
    """Same values and the same gradients (random cotangents, jitted backward) of both."""
    want, vjp_ref = jax.vjp(f_xla, *args)
    got, vjp = jax.vjp(f_cpu, *args)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(g, w, rtol=rtol, atol=atol)
    cts = jax.tree.map(lambda w: jnp.asarray(rng.normal(size=w.shape), w.dtype), want)
    for g, w in zip(jax.jit(vjp)(cts), vjp_ref(cts)):
        np.testing.assert_allclose(g, w, rtol=rtol, atol=atol)


def test_both_sets_provide_every_kernel():
    assert set(KERNEL_SETS) == {"xla", "cpu"}
    fields = [f.name for f in dataclasses.fields(KERNEL_SETS["xla"])]
    for name in fields:
        assert getattr(KERNEL_SETS["xla"], name) is getattr(xla, name)
        assert getattr(KERNEL_SETS["cpu"], name) is getattr(cpu, name)
    with pytest.raises(ValueError, match="kernels = 'auto': expected one of"):
        kernel_set("auto")


@pytest.mark.parametrize("shape,k,s,pad", [((2, 12, 12, 5), 3, 1, ((1, 1), (1, 1))),
                                           ((2, 12, 12, 5), 5, 2, ((2, 2), (2, 2))),
                                           ((1, 37, 21, 3), 5, 2, ((2, 2), (2, 2))),  # 19 output rows: 2 blocks
                                           ((2, 34, 34, 4), 3, 2, ((0, 1), (0, 1))),  # TF-same, asymmetric
                                           ((1, 20, 18, 3), 5, 2, ((1, 2), (1, 2))),
                                           ((1, 40, 9, 2), 3, 1, ((1, 1), (1, 1)))])  # 40 rows: 3 blocks, padded
def test_depthwise_conv(shape, k, s, pad):
    """The shifted-slice sum and its hand-written backward (phase-split input gradient,
    row-block weight gradient) against XLA's grouped convolution, on odd sizes that exercise
    every edge case."""
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, shape[-1])), jnp.float32)
    _check_vjp(lambda a, b: cpu.depthwise_conv(a, b, s, pad), lambda a, b: xla.depthwise_conv(a, b, s, pad),
               (x, w), rng)


@pytest.mark.parametrize("shape,k,s,pad,d", [((2, 13, 11, 3), 3, 2, ((1, 1), (1, 1)), 1),
                                             ((1, 20, 18, 4), 7, 2, ((3, 3), (3, 3)), 1),  # the BEV encoders' conv1
                                             ((2, 16, 16, 3), 3, 2, ((0, 1), (0, 1)), 1),  # TF-same stem
                                             ((1, 9, 12, 2), 5, 3, ((2, 2), (2, 2)), 1),
                                             ((2, 10, 9, 3), 3, 1, ((1, 1), (1, 1)), 1),  # ResNet / head 3×3
                                             ((1, 12, 11, 2), 3, 1, ((4, 4), (4, 4)), 4),  # ASPP (dilated)
                                             ((1, 12, 11, 2), 3, 2, ((2, 2), (2, 2)), 2)])  # strided dilated: XLA's
def test_conv2d(shape, k, s, pad, d):
    """The convolution's hand-written backward (per-tap kernel gradient; phase-split input
    gradient when strided) against autodiff of XLA's convolution."""
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, shape[-1], 5)), jnp.float32)
    _check_vjp(lambda a, b: cpu.conv2d(a, b, s, pad, d), lambda a, b: xla.conv2d(a, b, s, pad, d), (x, w), rng)


def test_pointwise_conv():
    """The 1×1 convolution's hand-written backward against autodiff of the same einsum."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 5, 7, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 4)), jnp.float32)
    _check_vjp(cpu.pointwise_conv, xla.pointwise_conv, (x, w), rng)


def test_gated_pointwise_conv():
    """The gated 1×1 convolution's backward (no x · gate formed) against autodiff of
    pointwise_conv(x · gate, w), gradients for x, the gate and the kernel."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(3, 5, 4, 6)), jnp.float32)
    gate = jnp.asarray(rng.uniform(size=(3, 1, 1, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 4)), jnp.float32)
    _check_vjp(cpu.gated_pointwise_conv, xla.gated_pointwise_conv, (x, gate, w), rng)
    np.testing.assert_allclose(cpu.gated_pointwise_conv(x, gate, w),
                               np.einsum("bhwi,io->bhwo", np.asarray(x) * np.asarray(gate), np.asarray(w)),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("activation", [None, "relu", "swish"])
@pytest.mark.parametrize("loc", [1.5, 40.0])  # 40: a mean 20 standard deviations from zero
def test_batch_norm_train(activation, loc):
    """Training BatchNorm (and the activation that follows it) with its hand-written backward
    against autodiff of the two-pass formula, with cotangents on the output and on the mean and
    variance outputs; the forward against the formula written out here. The backward expands
    x − mean (Σg·x − mean·Σg), so an input far from zero mean is checked too."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(loc, 2.0, size=(2, 6, 5, 7)), jnp.float32)
    scale = jnp.asarray(rng.normal(1.0, 0.3, size=(7,)), jnp.float32)
    bias = jnp.asarray(rng.normal(size=(7,)), jnp.float32)
    _check_vjp(lambda a, sc, b: cpu.batch_norm_train(a, sc, b, 1e-3, activation),
               lambda a, sc, b: xla.batch_norm_train(a, sc, b, 1e-3, activation), (x, scale, bias), rng, rtol=1e-4)
    xs = np.asarray(x, np.float64)
    y = (xs - xs.mean((0, 1, 2))) / np.sqrt(xs.var((0, 1, 2)) + 1e-3) * np.asarray(scale) + np.asarray(bias)
    want = {None: y, "relu": np.maximum(y, 0), "swish": y / (1 + np.exp(-y))}[activation]
    np.testing.assert_allclose(cpu.batch_norm_train(x, scale, bias, 1e-3, activation)[0], want, rtol=1e-4, atol=1e-5)


def test_xla_kernels_are_xla_operations_only():
    """Under "xla" nothing has a custom_vjp (GPU/TPU differentiate XLA's own operations); under
    "cpu" each of the five kernels has its hand-written one."""
    x = jnp.ones((2, 8, 8, 4), jnp.float32)
    w3, w1 = jnp.ones((3, 3, 4, 4), jnp.float32), jnp.ones((4, 4), jnp.float32)
    wd, sc = jnp.ones((3, 3, 4), jnp.float32), jnp.ones((4,), jnp.float32)

    def loss(ops, a):
        y = ops.conv2d(a, w3, 2, ((1, 1), (1, 1)), 1)
        y = ops.depthwise_conv(ops.pointwise_conv(y, w1), wd, 1, ((1, 1), (1, 1)))
        y = ops.gated_pointwise_conv(y, sc.reshape(1, 1, 1, 4), w1)
        return jnp.sum(ops.batch_norm_train(y, sc, sc, 1e-5, "swish")[0] ** 2)

    for name, custom in (("xla", 0), ("cpu", 5)):
        jaxpr = str(jax.make_jaxpr(lambda a: loss(kernel_set(name), a))(x))
        assert jaxpr.count("custom_vjp_call") == custom, name


def test_model_gives_the_same_outputs_and_gradients_with_either_set(tiny_model_inputs):
    """The whole tiny network in training mode: logits and every parameter's gradient."""
    from jparking.models import ParkingModel

    cfg, variables, batch = tiny_model_inputs
    rngs = {"dropout": jax.random.key(1), "noise": jax.random.key(2)}
    results = {}
    for name in ("xla", "cpu"):
        model = ParkingModel(cfg.replace(model=dataclasses.replace(cfg.model, kernels=name)))

        def loss(params):
            out, _ = model.apply({**variables, "params": params}, batch, train=True, rngs=rngs,
                                 mutable=["batch_stats"])
            return jnp.sum(out["logits"] * jnp.cos(jnp.arange(out["logits"].size).reshape(out["logits"].shape))), out

        (_, out), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])
        results[name] = (out["logits"], grads)
    np.testing.assert_allclose(results["cpu"][0], results["xla"][0], rtol=1e-4, atol=1e-4)
    flat_xla = jax.tree_util.tree_leaves_with_path(results["xla"][1])
    flat_cpu = jax.tree.leaves(results["cpu"][1])
    # float rounding of the whole backward pass, on the scale of the largest gradient (some are
    # exactly zero in exact arithmetic, e.g. the attention keys' bias, and differ by noise)
    scale = max(float(jnp.max(jnp.abs(g))) for _, g in flat_xla)
    for (path, want), got in zip(flat_xla, flat_cpu):
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5 * scale, err_msg=jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def tiny_model_inputs():
    from jparking.models import init_variables
    from jparking.models.parking_model import dummy_batch

    cfg = load_config("configs/tiny.yaml")
    rng = np.random.default_rng(6)
    batch = dummy_batch(cfg, 2)
    batch["images"] = jnp.asarray(rng.normal(size=batch["images"].shape), jnp.float32)
    batch["target"] = jnp.asarray([[1.0, -2.0], [-3.0, 0.5]], jnp.float32)
    batch["tokens"] = jnp.asarray(rng.integers(0, cfg.data.token_nums, size=batch["tokens"].shape), jnp.int32)
    return cfg, init_variables(cfg, jax.random.key(0), 2), batch


def test_auto_is_resolved_once_and_written(tmp_path):
    """"auto" is this backend's set ("xla" with several CPU devices in one process); a run's
    config (`resolve_config`, as train_and_evaluate writes it) records the resolved name, which
    loads back unchanged."""
    want = "cpu" if jax.default_backend() == "cpu" and jax.local_device_count() == 1 else "xla"
    assert resolve("auto") == want and resolve("xla") == "xla" and resolve("cpu") == "cpu"
    cfg = load_config("configs/tiny.yaml")
    assert cfg.model.kernels == "auto"
    run_cfg = resolve_config(cfg)
    assert run_cfg.model.kernels == want and resolve_config(run_cfg) is run_cfg
    save_config(run_cfg, tmp_path / "config.yaml")
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["model"]["kernels"] == want
    assert load_config(tmp_path / "config.yaml") == run_cfg
