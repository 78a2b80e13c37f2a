"""The oriented and the coverage target heat maps (jparking's options)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jparking.config import ModelConfig
from jparking.models.target import drop_targets, target_heatmap


def test_oriented_heatmap_marks_the_parked_car_rectangle():
    """target_shape oriented: ones on [-range, +length] along the heading, ±range across it."""
    m = dataclasses.replace(ModelConfig(), target_shape="oriented", target_range=1.0, target_length=3.0,
                            bev_x_bound=(-10.0, 10.0, 0.5), bev_y_bound=(-10.0, 10.0, 0.5))
    target = jnp.array([[2.0, -1.0, np.pi / 2]], jnp.float32)  # heading along +y
    heat = np.asarray(target_heatmap(target, m))[0, :, :, 0]
    cx = -10.0 + (np.arange(40) + 0.5) * 0.5
    along = cx[None, :] - (-1.0)  # along +y
    across = -(cx[:, None] - 2.0)
    want = (along >= -1.0) & (along <= 3.0) & (np.abs(across) <= 1.0)
    np.testing.assert_array_equal(heat, want.astype(np.float32))
    assert heat.sum() == 4 * 8  # 2 m across, 4 m along at 0.5 m cells


def _coverage_cfg():
    return dataclasses.replace(ModelConfig(), target_shape="square_coverage", target_range=1.0,
                               bev_x_bound=(-10.0, 10.0, 0.5), bev_y_bound=(-10.0, 10.0, 0.5))


def test_coverage_heatmap_holds_each_cells_share_of_the_square():
    """target_shape square_coverage: r = int(1.0 / 0.5) = 2, so the square has half-side 1.25 m
    around the point itself; a point on a cell centre gives the reference's 5x5 cells of ones."""
    m = _coverage_cfg()
    on_centre = np.asarray(target_heatmap(jnp.array([[2.25, -0.75]], jnp.float32), m))[0, :, :, 0]
    binary = np.asarray(target_heatmap(jnp.array([[2.25, -0.75]], jnp.float32),
                                       dataclasses.replace(m, target_shape="square")))[0, :, :, 0]
    np.testing.assert_allclose(on_centre, binary, atol=1e-6)
    assert binary.sum() == 25
    # 0.1 m further along x and 0.2 m along y: the square covers x in [1.1, 3.6], y in [-1.8, 0.7]
    heat = np.asarray(target_heatmap(jnp.array([[2.35, -0.55]], jnp.float32), m))[0, :, :, 0]
    ix = lambda x: int(round((x + 10.0) / 0.5 - 0.5))  # the cell whose centre is x  # noqa: E731
    assert heat[ix(2.25), ix(-0.75)] == 1.0
    np.testing.assert_allclose(heat[ix(1.25), ix(-0.75)], 0.8, atol=1e-5)  # cell [1.0, 1.5]: from 1.1
    np.testing.assert_allclose(heat[ix(3.25), ix(-0.75)], 1.0, atol=1e-5)  # [3.0, 3.5] inside
    np.testing.assert_allclose(heat[ix(3.75), ix(-0.75)], 0.2, atol=1e-5)  # [3.5, 4.0]: up to 3.6
    np.testing.assert_allclose(heat[ix(3.75), ix(0.75)], 0.2 * 0.4, atol=1e-5)  # x 0.2, y [0.5, 1.0] up to 0.7
    np.testing.assert_allclose(heat[ix(1.25), ix(-1.75)], 0.8 * 0.6, atol=1e-5)  # y [-2.0, -1.5]: from -1.8
    assert heat[ix(0.75), ix(-0.75)] == 0.0 and heat[ix(4.25), ix(-0.75)] == 0.0
    np.testing.assert_allclose(heat.sum(), 25.0, rtol=1e-5)  # the square's area in cells
    # the map's centroid is the point itself, which the binary square rounds to its cell
    c = -10.0 + (np.arange(40) + 0.5) * 0.5
    np.testing.assert_allclose([(heat.sum(1) * c).sum() / heat.sum(), (heat.sum(0) * c).sum() / heat.sum()],
                               [2.35, -0.55], atol=1e-5)


def test_drop_targets_zeroes_whole_maps_at_the_rate():
    """model.target_dropout: each sample's map is either all zeros or unchanged, zeroed with the
    given probability (4000 samples at 0.3: within 4.5 standard deviations of 1200)."""
    m = dataclasses.replace(ModelConfig(), bev_x_bound=(-10.0, 10.0, 0.5), bev_y_bound=(-10.0, 10.0, 0.5))
    targets = jnp.asarray(np.random.default_rng(0).uniform(-6, 6, (4000, 2)), jnp.float32)
    heat = target_heatmap(targets, m)
    out = np.asarray(drop_targets(heat, 0.3, jax.random.key(3)))
    heat = np.asarray(heat)
    zero = ~out.any(axis=(1, 2, 3))
    np.testing.assert_array_equal(out[~zero], heat[~zero])
    assert heat.any(axis=(1, 2, 3)).all()  # every map had ones to drop
    sd = np.sqrt(4000 * 0.3 * 0.7)
    assert abs(zero.sum() - 1200) < 4.5 * sd
