"""Lift-splat: camera features → a BEV feature map in the ego frame (docs/design.md §4.1–4.3).

Axis legend: B batch, N cameras, D depth bins, h w feature map (H/8, W/8), C channels,
X Y Z BEV cells (X first: forward), P points.

- Frustum (D, h, w, 3): u = linspace(0, W−1, w), v = linspace(0, H−1, h), d = the depth bins;
  each point is (u·d, v·d, d).
- Geometry: the model receives extrinsics = veh2cam (ego → optical camera frame), so a frustum
  point goes K⁻¹ → inverse(veh2cam) → ego xyz (metres).
- Splat: every point's feature is summed into the cell trunc((p − bound_min)/res) of an X×Y×Z
  grid with a scatter-add (no sort); points outside the grid are dropped. Truncation toward zero
  is the reference's: points up to one cell below bound_min land in cell 0. The BEV map is
  (B, X, Y, Z·C), channels z-major (as the reference's concat of z slices).
- Without a depth distribution the camera feature is copied to every depth bin; with one, each
  bin gets softmax(depth logits) × feature.

Parameters: `lss_bev_model/cam_encoder/...` (see camera_encoder.py). The reference's buffers
`frustum`, `bev_res`, `bev_start_pos`, `bev_dim` are constants here, not variables.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from jparking.config import ModelConfig
from jparking.geometry import feature_pixels
from jparking.models.camera_encoder import CameraEncoder


def make_frustum(image_hw: tuple[int, int], downsample: int, d_bound: tuple[float, float, float]) -> np.ndarray:
    """(D, h, w, 3) frustum points (u·d, v·d, d) in pixels × metres, float32."""
    lo, hi, step = d_bound
    num_d = int(round((hi - lo) / step))
    ds = (lo + step * np.arange(num_d, dtype=np.float64)).reshape(-1, 1, 1)
    us, vs = feature_pixels(image_hw, downsample)
    us, vs = us.reshape(1, 1, -1), vs.reshape(1, -1, 1)
    ds, vs, us = np.broadcast_arrays(ds, vs, us)
    return np.stack([us * ds, vs * ds, ds], axis=-1).astype(np.float32)


def geometry(frustum_dhw3: jax.Array, intrinsics_bn33: jax.Array, veh2cam_bn44: jax.Array) -> jax.Array:
    """Ego-frame xyz (B, N, D, h, w, 3) of every frustum point."""
    cam2veh = jnp.linalg.inv(veh2cam_bn44.astype(jnp.float32))
    k_inv = jnp.linalg.inv(intrinsics_bn33.astype(jnp.float32))
    rot = jnp.einsum("bnij,bnjk->bnik", cam2veh[..., :3, :3], k_inv)
    return (jnp.einsum("bnij,dhwj->bndhwi", rot, frustum_dhw3, precision="highest")
            + cam2veh[:, :, None, None, None, :3, 3])


def cell_ids(points_b3: jax.Array, bounds: tuple[tuple[float, float, float], ...]) -> tuple[jax.Array, jax.Array]:
    """Flat cell index ((x·Y) + y)·Z + z of (..., 3) ego points and whether the point is in the grid."""
    flat = jnp.zeros(points_b3.shape[:-1], jnp.int32)
    inside = jnp.ones(points_b3.shape[:-1], bool)
    for axis, (lo, hi, res) in enumerate(bounds):
        n = int(round((hi - lo) / res))
        idx = jnp.trunc((points_b3[..., axis] - lo) / res)  # toward zero, as the reference's .long()
        inside &= (idx >= 0) & (idx < n)
        flat = flat * n + jnp.clip(idx, 0, n - 1).astype(jnp.int32)
    return flat, inside


def splat(features_pc: jax.Array, ids_p: jax.Array, inside_p: jax.Array, num_cells: int) -> jax.Array:
    """Scatter-add (P, C) features into (num_cells, C); points with `inside` false are dropped.
    Accumulates in float32."""
    ids = jnp.where(inside_p, ids_p, num_cells)  # out of range -> dropped by the scatter
    out = jnp.zeros((num_cells, features_pc.shape[-1]), jnp.float32)
    return out.at[ids].add(features_pc.astype(jnp.float32), mode="drop")


class LiftSplatShoot(nn.Module):
    """(B, N, H, W, 3) images + K (B, N, 3, 3) + veh2cam (B, N, 4, 4) → (BEV (B, X, Y, Z·C), depth
    logits (B, N, h, w, D) with `use_depth_distribution`, else None, the camera features before
    the lift (B, N, h, w, C))."""

    model: ModelConfig
    image_hw: tuple[int, int]
    kernels: str = "xla"  # jparking.kernels: "xla" or "cpu" (`model.kernels` resolved)

    @nn.compact
    def __call__(self, images_bnhw3: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array,
                 train: bool) -> tuple[jax.Array, jax.Array | None, jax.Array]:
        m = self.model
        dt = jnp.bfloat16 if m.dtype == "bfloat16" else jnp.float32
        b, n, h, w, _ = images_bnhw3.shape
        enc = CameraEncoder(m.backbone, m.backbone_width_scale, m.backbone_depth_scale, m.drop_connect_rate,
                            m.bev_channels, m.aspp_channels, m.aspp_rates, m.aspp_dropout,
                            m.depth_bins if m.use_depth_distribution else 0, dt, self.kernels, name="cam_encoder")
        feat, depth = enc(images_bnhw3.reshape(b * n, h, w, 3), train)
        fh, fw, c = feat.shape[1:]
        frustum = jnp.asarray(make_frustum(self.image_hw, m.bev_down_sample, m.d_bound))
        d = frustum.shape[0]
        if (fh, fw) != frustum.shape[1:3]:
            raise ValueError(f"camera feature map {fh}×{fw} does not match the frustum {frustum.shape[1:3]}")
        geom = geometry(frustum, intrinsics, extrinsics)  # (B, N, D, h, w, 3)
        ids, inside = cell_ids(geom, (m.bev_x_bound, m.bev_y_bound, m.bev_z_bound))
        nx, ny, nz = m.bev_shape
        ids = ids + (jnp.arange(b, dtype=jnp.int32) * (nx * ny * nz))[:, None, None, None, None]
        feat_bnhwc = feat.reshape(b, n, fh, fw, c)
        if depth is None:
            vals = jnp.broadcast_to(feat_bnhwc[:, :, None], (b, n, d, fh, fw, c))
        else:
            depth = depth.reshape(b, n, fh, fw, d)
            prob = jax.nn.softmax(depth.astype(jnp.float32), axis=-1)
            vals = jnp.einsum("bnhwd,bnhwc->bndhwc", prob.astype(feat.dtype), feat_bnhwc)
        bev = splat(vals.reshape(-1, c), ids.reshape(-1), inside.reshape(-1), b * nx * ny * nz)
        return bev.reshape(b, nx, ny, nz * c).astype(dt), depth, feat_bnhwc
