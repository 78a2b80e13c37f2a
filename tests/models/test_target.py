"""The oriented target heat map (jparking's option)."""

import dataclasses

import jax.numpy as jnp
import numpy as np

from jparking.config import ModelConfig
from jparking.models.target import target_heatmap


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
