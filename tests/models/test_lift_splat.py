"""Frustum geometry and the scatter-add splat."""

import jax
import jax.numpy as jnp
import numpy as np

from jparking import geometry as geo
from jparking.models.lift_splat import cell_ids, geometry, make_frustum, splat

BOUNDS = ((-10.0, 10.0, 0.5), (-10.0, 10.0, 0.5), (-10.0, 10.0, 20.0))


def _numpy_splat(points, feats, bounds):
    shape = [int(round((hi - lo) / r)) for lo, hi, r in bounds]
    out = np.zeros((int(np.prod(shape)), feats.shape[1]), np.float64)
    for p, f in zip(points, feats):
        idx = [int((p[a] - lo) / r) for a, (lo, hi, r) in enumerate(bounds)]  # int() truncates toward 0
        if all(0 <= i < n for i, n in zip(idx, shape)):
            out[(idx[0] * shape[1] + idx[1]) * shape[2] + idx[2]] += f
    return out


def test_splat_equals_numpy_accumulation_and_drops_outside_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-13, 13, size=(5000, 3)).astype(np.float32)
    pts[:10] = [[-10.2, 0, 0], [-10.6, 0, 0], [9.99, 9.99, 9.99], [10.0, 0, 0], [0, 0, 10.0],
                [0, 0, -10.3], [0, -10.49, 0], [3, 3, 11], [12, 12, 0], [-9.99, -9.99, -9.99]]
    feats = rng.normal(size=(5000, 3)).astype(np.float32)
    ids, inside = cell_ids(jnp.asarray(pts), BOUNDS)
    got = splat(jnp.asarray(feats), ids, inside, 40 * 40)
    want = _numpy_splat(pts, feats, BOUNDS)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-4)
    # truncation toward zero keeps points up to one cell below the lower bound (reference quirk)
    assert bool(inside[0]) and not bool(inside[1]) and bool(inside[2]) and not bool(inside[3])
    assert not bool(inside[4]) and bool(inside[5]) and bool(inside[6]) and not bool(inside[7])
    assert not bool(inside[8]) and bool(inside[9])
    assert np.isclose(float(got.sum()), want.sum(), atol=1e-3)  # nothing else was added


def test_gradients_flow_through_the_splat_to_the_features():
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform(-12, 12, size=(500, 3)), jnp.float32)
    feats = jnp.asarray(rng.normal(size=(500, 4)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(1600, 4)), jnp.float32)
    ids, inside = cell_ids(pts, BOUNDS)
    g = jax.grad(lambda f: jnp.sum(splat(f, ids, inside, 1600) * w))(feats)
    expected = jnp.where(inside[:, None], w[jnp.clip(ids, 0, 1599)], 0.0)
    np.testing.assert_allclose(g, expected, atol=1e-6)
    assert float(jnp.abs(g).sum()) > 0


def test_geometry_inverts_the_camera_projection():
    ks, v2c, _ = geo.camera_matrices(geo.REFERENCE_CAMERA_CONFIG, (64, 64))
    ego = np.array([[6.0, 0.5, 0.0], [1.0, 4.0, 0.0], [1.5, -4.0, 0.2], [-5.0, -0.3, 0.0]])  # one per camera
    frusta, want = [], []
    for cam in range(4):
        p_cam = v2c[cam, :3, :3] @ ego[cam] + v2c[cam, :3, 3]
        uvd = ks[cam] @ p_cam  # (u·d, v·d, d)
        assert uvd[2] > 0
        frusta.append(uvd)
        want.append(ego[cam])
    # all cameras share one frustum array in the model; test each camera with its own point
    for cam in range(4):
        f = jnp.asarray(frusta[cam], jnp.float32).reshape(1, 1, 1, 3)
        got = geometry(f, jnp.asarray(ks[None, cam:cam + 1], jnp.float32), jnp.asarray(v2c[None, cam:cam + 1], jnp.float32))
        np.testing.assert_allclose(np.asarray(got).reshape(3), want[cam], atol=1e-4)


def test_frustum_layout():
    f = make_frustum((256, 256), 8, (0.5, 12.5, 0.25))
    assert f.shape == (48, 32, 32, 3)
    np.testing.assert_allclose(f[:, 0, 0, 2], np.arange(0.5, 12.5, 0.25))
    np.testing.assert_allclose(f[0, 0, :, 0] / 0.5, np.linspace(0, 255, 32), rtol=1e-6)  # u along the last axis
    np.testing.assert_allclose(f[0, :, 0, 1] / 0.5, np.linspace(0, 255, 32), rtol=1e-6)  # v along h
