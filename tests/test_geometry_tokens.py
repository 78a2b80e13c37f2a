"""Geometry conventions and token arithmetic against hand computations."""

import math

import numpy as np
import pytest

from jparking import geometry, tokens


def test_pose_matrix_round_trip_and_convention():
    m = geometry.pose_to_matrix(1.0, 2.0, 0.5, math.radians(3), math.radians(40), math.radians(-7))
    pose = geometry.matrix_to_pose(m)
    np.testing.assert_allclose(pose, (1.0, 2.0, 0.5, math.radians(3), math.radians(40), math.radians(-7)), atol=1e-12)
    # Pure yaw of 90°: ego x axis points along world y.
    m = geometry.pose_to_matrix(0, 0, 0, 0, math.pi / 2, 0)
    np.testing.assert_allclose(m[:3, 0], [0, 1, 0], atol=1e-12)
    # Positive pitch looks down: the x axis gets a negative z component.
    m = geometry.pose_to_matrix(0, 0, 0, 0, 0, math.radians(30))
    assert m[2, 0] < 0


def test_world_to_ego():
    ego = geometry.pose_to_matrix(2.0, 1.0, 0.0, 0.0, math.pi / 2, 0.0)
    p = geometry.world_to_ego(ego, np.array([[2.0, 3.0, 0.0]]))
    np.testing.assert_allclose(p, [[2.0, 0.0, 0.0]], atol=1e-12)
    got = geometry.se2_to_ego(np.array([2.0, 1.0, math.pi / 2]), np.array([2.0, 3.0]))
    np.testing.assert_allclose(got, [2.0, 0.0], atol=1e-12)


def test_intrinsics_and_veh2cam():
    k = geometry.intrinsics_from_fov(480, 270, 127)
    f = 240 / math.tan(math.radians(63.5))
    np.testing.assert_allclose(k, [[f, 0, 240], [0, f, 135], [0, 0, 1]])
    ks = geometry.scale_intrinsics(k, 0.5, 2.0)
    np.testing.assert_allclose(ks, [[f / 2, 0, 120], [0, 2 * f, 270], [0, 0, 1]])
    # A camera at (1, 0, 1) looking forward: an ego point 5 m ahead at camera height is on the
    # optical axis at depth 4.
    cam = geometry.pose_to_matrix(1.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    v2c = geometry.veh2cam(cam)
    np.testing.assert_allclose(v2c @ [5.0, 0.0, 1.0, 1.0], [0, 0, 4, 1], atol=1e-12)
    # A point to the ego's left has negative optical x; above has negative optical y.
    np.testing.assert_allclose(v2c @ [5.0, 1.0, 2.0, 1.0], [-1, -1, 4, 1], atol=1e-12)
    kk, vv, cc = geometry.camera_matrices(geometry.REFERENCE_CAMERA_CONFIG, (256, 256))
    assert kk.shape == (4, 3, 3) and vv.shape == (4, 4, 4)
    np.testing.assert_allclose(kk[0, 0, 0], f * 256 / 480)


def test_tokenize_truncates():
    v = np.array([-12.0, 0.0, 0.01, -0.01, 11.999, 12.0])
    want = [int(((x + 12) / 24) * 1199) for x in v]
    np.testing.assert_array_equal(tokens.tokenize(v, 1200, 12.0), want)
    back = tokens.detokenize(tokens.tokenize(v, 1200, 12.0), 1200, 12.0)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, v, atol=24 / 1199)
    # the same formula on a jax array (the model's de-tokenisation) gives the same metres
    import jax.numpy as jnp
    on_device = tokens.detokenize(jnp.asarray(tokens.tokenize(v, 1200, 12.0)), 1200, 12.0)
    np.testing.assert_array_equal(np.asarray(on_device), back)
    with pytest.raises(ValueError, match="outside"):
        tokens.tokenize(np.array([12.5]), 1200, 12.0)


def test_sequence_layout_and_decode():
    pts = np.array([[1.0, -2.0], [3.0, 4.0]] + [[3.0, 4.0]] * 28)
    seq = tokens.make_sequence(pts, 2, token_nums=1200, xy_max=12.0)
    assert seq.shape == (63,) and seq[0] == 1200 and seq[5] == 1201 and (seq[6:] == 1202).all()
    got, n = tokens.sequence_to_points(seq, token_nums=1200, xy_max=12.0)
    assert n == 2
    np.testing.assert_allclose(got, pts[:2], atol=0.021)
