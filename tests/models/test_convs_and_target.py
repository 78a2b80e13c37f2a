"""Padding rules, Conv2d's centre-tap shortcut, the bilinear resize and the target heat map.
The kernels the layers compute with are tested in tests/kernels/."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jparking.models.convs import Conv2d, resize_bilinear, tf_static_padding, torch_padding
from jparking.models.efficientnet import block_specs
from jparking.models.target import target_heatmap


def test_b4_static_padding_differs_from_tf_same_only_in_block_6():
    _, blocks, s8_last, _ = block_specs("efficientnet-b4")
    assert len(blocks) == 22 and s8_last == 9 and blocks[-1].out_ch == 160 and blocks[s8_last].out_ch == 56
    size, differ = 128, []
    for i, b in enumerate(blocks):
        nominal = tf_static_padding(b.nominal_hw, b.kernel, b.stride)
        actual = tf_static_padding((size, size), b.kernel, b.stride)
        if nominal != actual:
            differ.append((i, nominal[0], actual[0]))
        size = -(-size // b.stride)
    assert differ == [(6, (2, 2), (1, 2))]
    _, blocks0, s8_0, _ = block_specs("efficientnet-b0")
    assert len(blocks0) == 11 and blocks0[-1].out_ch == 112 and blocks0[s8_0].out_ch == 40


def test_torch_padding_is_symmetric():
    assert torch_padding(3) == ((1, 1), (1, 1)) and torch_padding(7) == ((3, 3), (3, 3))
    assert torch_padding(3, 12) == ((12, 12), (12, 12))


@pytest.mark.parametrize("kernels", ["xla", "cpu"])
@pytest.mark.parametrize("hw,rate", [((16, 16), 24), ((16, 12), 16), ((16, 16), 12), ((5, 7), 6)])
def test_dilated_conv_equals_xla_when_only_the_centre_tap_sees_input(hw, rate, kernels):
    """Conv2d takes a dilated 3×3 conv whose off-centre taps read only padding (rate ≥ the map's
    size: the ASPP's rates 24 and 36 on a 16×16 map) as a 1×1 conv with the centre tap. Values
    and gradients, the off-centre taps' exact zeros included, against XLA's dilated
    convolution; rate 12 on 16×16 (partly inside) takes the general path, also checked."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(2, *hw, 3)), jnp.float32)
    conv = Conv2d(4, 3, padding=torch_padding(3, rate), dilation=rate, kernels=kernels)
    params = conv.init(jax.random.PRNGKey(0), x)

    def xla(a, w):
        return jax.lax.conv_general_dilated(a, w, (1, 1), torch_padding(3, rate), rhs_dilation=(rate, rate),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest")

    w = params["params"]["kernel"]
    y, vjp_ref = jax.vjp(xla, x, w)
    cot = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    got_y, vjp = jax.vjp(lambda a, p: conv.apply({"params": {"kernel": p}}, a), x, w)
    np.testing.assert_allclose(got_y, y, rtol=1e-5, atol=1e-5)
    gx, gw = vjp(cot)
    gx_ref, gw_ref = vjp_ref(cot)
    np.testing.assert_allclose(gx, gx_ref, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(gw, gw_ref, rtol=1e-5, atol=1e-4)
    if rate >= max(hw):
        off_centre = np.ones((3, 3), bool)
        off_centre[1, 1] = False
        assert np.all(np.asarray(gw)[off_centre] == 0)


def test_resize_matches_pytorch_bilinear_align_corners_false():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 3, 10, 7)).astype(np.float32)
    for size in ((20, 14), (16, 9), (5, 4)):
        want = torch.nn.functional.interpolate(torch.from_numpy(x), size=size, mode="bilinear",
                                               align_corners=False).numpy()
        got = resize_bilinear(jnp.asarray(x.transpose(0, 2, 3, 1)), size)
        np.testing.assert_allclose(np.asarray(got).transpose(0, 3, 1, 2), want, atol=1e-5)


def test_target_heatmap_square_noise_and_clipping(tiny_cfg):
    m = tiny_cfg.model  # 50×50 cells of 0.4 m; r = int(1.4/0.4) = 3; jitter T = int(0.5/0.4) = 1
    heat = np.asarray(target_heatmap(jnp.array([[0.1, 0.1], [-9.9, 9.9]]), m))
    assert heat.shape == (2, 50, 50, 1)
    xs, ys = np.nonzero(heat[0, :, :, 0])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (22, 28, 22, 28)  # cell 25 ± 3
    xs, ys = np.nonzero(heat[1, :, :, 0])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (0, 3, 46, 49)  # clipped at the border
    # jitter trunc(u·2T − T) with T = int(1.3/0.4) = 3 cells: offsets −2..2 (trunc toward zero)
    m = dataclasses.replace(m, target_noise_threshold=1.3)
    noisy = np.asarray(target_heatmap(jnp.zeros((512, 2)), m, jax.random.key(0)))
    centres = np.stack([np.nonzero(h[:, :, 0].any(1))[0].mean() for h in noisy])
    assert set(np.unique(centres)) == {23.0, 24.0, 25.0, 26.0, 27.0}
    assert noisy.sum(axis=(1, 2, 3)).min() == 49
