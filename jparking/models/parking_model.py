"""The whole ParkingE2E network and its planning entry point (docs/design.md §4).

Axis legend: B batch, N cameras (front, left, right, rear), H W image, X Y BEV cells (X forward),
C channels, T tokens, P points (30), V vocabulary.

    images (B, N, H, W, 3) ─ lss_bev_model ─→ camera BEV (B, 200, 200, 64) ─ image_res_encoder ─┐
    target (B, 2) ─ heat map (B, 200, 200, 1) ─ target_res_encoder ────────────────────────────┤
                                   fused (B, 16, 16, 256) ←── bev_query | plus | bev_concat ───┘
    fused ─→ memory ─→ trajectory_decoder (tokens) or the GRU baseline (points)
      (model.image_tokens: the memory also holds one token per camera from its features before
       the lift, image_tokens (B, N, E))
    camera BEV ─ bev_seg_head (model.bev_seg_head only) ─→ BEV logits (B, 200, 200, 3)
    fused ─ heading_head (model.heading_head only) ─→ the parked heading's (cos, sin) (B, 2)
      (or the camera path's encoded map ─→ the slot axis's (cos 2ψ, sin 2ψ), heading_head_input: camera;
       or the camera features before the lift, heading_head_input: image)

Public API:
    model = ParkingModel(cfg)
    variables = init_variables(cfg, rng, batch_size=1)          # {'params', 'batch_stats'}
    out, new_vars = model.apply(variables, batch, train=True, rngs={'dropout': k1, 'noise': k2},
                                mutable=['batch_stats'])
    plan = make_plan_fn(cfg); res = plan(variables, images, intrinsics, extrinsics, target)

`batch`: images (B, N, H, W, 3) uint8 RGB (normalised on the device, `normalise_images`) or
float32 ImageNet-normalised; intrinsics (B, N, 3, 3) for H×W;
extrinsics (B, N, 4, 4) veh2cam; target (B, 2) ego metres; tokens (B, seq_len) int32
(transformer decoder); points/num_points are not used by the network (the GRU loss uses them).
Output: {'logits': (B, seq_len − 1, V)} for the transformer decoder (input tokens[:, :-1]), or
{'points': (B, P, 2)} for the GRU decoder; with `model.bev_seg_head` also 'bev_logits'
(B, X, Y, 3) float32, the per-cell scores of free, occupied, target slot (train and eval mode);
with `model.heading_head` 'heading' (B, 2) float32, the predicted (cos, sin) of the parked heading;
with `model.use_depth_distribution` 'depth_logits' (B, N, h, w, D), the lift's per-cell scores
of the depth bins (what `train.depth_weight` supervises).

Parameter tree: top-level names are the reference's (`lss_bev_model`, `image_res_encoder`,
`target_res_encoder`, `bev_query`, `trajectory_decoder`; `bev_concat` for concat fusion;
jparking's `bev_seg_head`, `heading_head` and `image_tokens` only with `model.bev_seg_head` /
`model.heading_head` / `model.image_tokens`, which the reference has not). The general rule
from a reference state-dict key to a flax path: split at ".", append every numeric
component to the preceding one with "_" (`_blocks.3` → `_blocks_3`, `layer1.0` → `layer1_0`,
`feature_layer_1.0.convs.2.1` → `feature_layer_1_0/convs_2_1`), drop the `parking_model.`
prefix; then the leaf: conv `weight` → `kernel` (O,I,kh,kw → kh,kw,I,O), linear `weight` →
`kernel` (transposed), BN/LN `weight` → `scale`, `running_mean/var` → batch_stats `mean/var`,
embedding `weight` → `embedding`, `in_proj_weight/bias` → split into `q_proj`, `k_proj`, `v_proj`.
The buffers `frustum`, `bev_*` and the unused ResNet `layer4` have no counterpart.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from jparking.config import DATA_LOADER_FIELDS, Config, DataConfig
from jparking.kernels import resolve as resolve_kernels
from jparking.tokens import detokenize
from jparking.models.bev_encoder import BevEncoder
from jparking.models.convs import Conv2d, torch_bn, torch_padding
from jparking.models.fusion import BevConcat, BevQuery, fuse_plus
from jparking.models.gru_decoder import GRUDecoder
from jparking.models.lift_splat import LiftSplatShoot
from jparking.models.target import drop_targets, target_heatmap
from jparking.sim.bev_map import NUM_CLASSES
from jparking.models.trajectory_decoder import DecodeResult, TrajectoryDecoder, memory_from_fused
from jparking.models import trajectory_decoder as _td


def compute_dtype(cfg: Config):
    return jnp.bfloat16 if cfg.model.dtype == "bfloat16" else jnp.float32


class BevSegHead(nn.Module):
    """Camera BEV (B, X, Y, C) → per-cell class logits (B, X, Y, classes) float32:
    3×3 conv → BN → ReLU → 1×1 conv with bias."""

    hidden: int
    classes: int = 3
    dtype: Any = jnp.float32
    kernels: str = "xla"  # jparking.kernels

    @nn.compact
    def __call__(self, bev_bxyc: jax.Array, train: bool) -> jax.Array:
        dt, kn = self.dtype, self.kernels
        x = Conv2d(self.hidden, 3, 1, torch_padding(3), dtype=dt, kernels=kn, name="conv1")(bev_bxyc)
        x = torch_bn(dt, kn, "bn1", "relu")(x, train)
        return Conv2d(self.classes, 1, use_bias=True, dtype=dt, kernels=kn, name="conv2")(x).astype(jnp.float32)


class HeadingHead(nn.Module):
    """Fused BEV map (B, X', Y', C) → (B, 2) float32, the parked heading's (cos, sin) in the ego
    frame (or, on the camera path's encoded map, the slot axis's (cos 2ψ, sin 2ψ)): 1×1 conv to
    8 channels, flatten, Dense 64, ReLU, Dense 2."""

    dtype: Any = jnp.float32
    kernels: str = "xla"  # jparking.kernels

    @nn.compact
    def __call__(self, fused_bxyc: jax.Array) -> jax.Array:
        x = Conv2d(8, 1, use_bias=True, dtype=self.dtype, kernels=self.kernels, name="squeeze")(fused_bxyc)
        x = nn.relu(nn.Dense(64, dtype=self.dtype, name="fc1")(x.reshape(x.shape[0], -1)))
        return nn.Dense(2, dtype=self.dtype, name="fc2")(x).astype(jnp.float32)


class ImageTokens(nn.Module):
    """The camera features before the lift (B, N, h, w, C) → (B, N, E) decoder memory tokens, one
    per camera: a 1×1 conv to 8 channels, flatten, Dense E (both shared by the cameras), plus a
    learned embedding of each camera, LayerNorm. What a camera shows reaches the decoder without
    the lift, the BEV encoder and the fusion in between (docs/design.md §4.6)."""

    dim: int
    dtype: Any = jnp.float32
    kernels: str = "xla"  # jparking.kernels

    @nn.compact
    def __call__(self, feat_bnhwc: jax.Array) -> jax.Array:
        b, n, h, w, c = feat_bnhwc.shape
        x = Conv2d(8, 1, use_bias=True, dtype=self.dtype, kernels=self.kernels, name="squeeze")(
            feat_bnhwc.reshape(b * n, h, w, c))
        x = nn.Dense(self.dim, dtype=self.dtype, name="proj")(x.reshape(b, n, h * w * 8))
        x = x + self.param("camera_embed", nn.initializers.normal(0.02), (n, self.dim), jnp.float32).astype(x.dtype)
        return nn.LayerNorm(dtype=self.dtype, name="norm")(x)


PER_IMAGE_EPS = 1e-3


def normalise_images(images: jax.Array, data_cfg) -> jax.Array:
    """(..., H, W, 3) uint8 RGB images (resized, as the input pipeline sends them: 4x fewer bytes
    than float32) -> ImageNet-normalised float32, (v / 255 - mean) / std, on the device; float
    images are taken as ImageNet-normalised already (the reference's convention). With
    `data.image_norm: per_image` each image is then standardised by its own mean and standard
    deviation over (H, W, 3): z = (x - mean) / (std + PER_IMAGE_EPS)."""
    if images.dtype == jnp.uint8:
        mean = jnp.asarray(data_cfg.image_mean, jnp.float32)
        std = jnp.asarray(data_cfg.image_std, jnp.float32)
        images = (images.astype(jnp.float32) / jnp.float32(255.0) - mean) / std
    if data_cfg.image_norm == "per_image":
        axes = (-3, -2, -1)
        mu = jnp.mean(images, axis=axes, keepdims=True)
        sd = jnp.std(images, axis=axes, keepdims=True)
        images = (images - mu) / (sd + PER_IMAGE_EPS)
    return images


class ParkingModel(nn.Module):
    """ParkingE2E: surround images + target → token logits (or GRU points).

    The convolutions and BatchNorms compute with the kernels of `model.kernels`; a config whose
    value is still "auto" (one that no run has resolved and written: tests, notebooks) is
    resolved here, the one place below the config that asks for the backend."""

    cfg: Config

    def setup(self):
        m, dt = self.cfg.model, compute_dtype(self.cfg)
        kn = resolve_kernels(m.kernels)
        self.lss_bev_model = LiftSplatShoot(m, tuple(self.cfg.data.image_size), kn)
        self.image_res_encoder = BevEncoder(m.bev_encoder_size, m.bev_encoder_channels, dtype=dt, kernels=kn)
        self.target_res_encoder = BevEncoder(m.bev_encoder_size, m.bev_encoder_channels, dtype=dt, kernels=kn)
        if m.fusion_method == "query":
            self.bev_query = BevQuery(m.query_en_layers, m.query_en_heads, m.query_en_ff, m.query_en_dropout, dt)
        elif m.fusion_method == "concat":
            self.bev_concat = BevConcat(dt, kn)
        if m.decoder_method == "transformer":
            self.trajectory_decoder = TrajectoryDecoder(**decoder_fields(self.cfg))
        else:
            self.trajectory_decoder = GRUDecoder(m.gru_mlp, m.gru_hidden, self.cfg.data.num_points, dt)
        if m.bev_seg_head:
            self.bev_seg_head = BevSegHead(m.bev_channels, NUM_CLASSES, dt, kn)
        if m.heading_head:
            self.heading_head = HeadingHead(dt, kn)
        if m.image_tokens:
            self.image_tokens = ImageTokens(m.tf_de_dim, dt, kn)

    def encode(self, images, intrinsics, extrinsics, target, train: bool = False) -> jax.Array:
        """Images (B, N, H, W, 3), K (B, N, 3, 3), veh2cam (B, N, 4, 4), target (B, 2) →
        fused BEV map (B, X', Y', C) (16×16×256 for the defaults)."""
        return self.encode_with_bev(images, intrinsics, extrinsics, target, train)[0]

    def encode_with_bev(self, images, intrinsics, extrinsics, target, train: bool = False):
        """(fused BEV map, camera BEV map (B, X, Y, Z·C), depth logits (B, N, h, w, D) or None,
        the camera path's encoded map (B, X', Y', C) before fusion, the camera features before the
        lift (B, N, h, w, C)) of `encode`."""
        m = self.cfg.model
        bev, depth, img_feat = self.lss_bev_model(normalise_images(images, self.cfg.data), intrinsics, extrinsics, train)
        noise = self.make_rng("noise") if (train and m.add_noise_to_target) else None
        heat = target_heatmap(target, m, noise)
        if train and m.target_dropout > 0:
            heat = drop_targets(heat, m.target_dropout, self.make_rng("noise"))
        cam_feat = self.image_res_encoder(bev, train)
        tgt_feat = self.target_res_encoder(heat, train)
        if m.fusion_method == "query":
            fused = self.bev_query(tgt_feat, cam_feat, train)
        elif m.fusion_method == "concat":
            fused = self.bev_concat(tgt_feat, cam_feat, train)
        else:
            fused = fuse_plus(tgt_feat, cam_feat)
        return fused, bev, depth, cam_feat, img_feat

    def memory(self, fused_bxyc: jax.Array, img_feat_bnhwc: jax.Array | None = None) -> jax.Array:
        """The decoder's memory (B, S, E): the fused map's tokens, then with `model.image_tokens`
        one token per camera from its features before the lift (`img_feat_bnhwc`)."""
        mem = memory_from_fused(fused_bxyc, self.cfg.model.memory_layout)
        if self.cfg.model.image_tokens:
            mem = jnp.concatenate([mem, self.image_tokens(img_feat_bnhwc).astype(mem.dtype)], axis=1)
        return mem

    def encode_memory(self, images, intrinsics, extrinsics, target, train: bool = False) -> jax.Array:
        """Images, K, veh2cam, target (as `encode`) → the decoder's memory (B, S, E) (`memory`)."""
        fused, _, _, _, img_feat = self.encode_with_bev(images, intrinsics, extrinsics, target, train)
        return self.memory(fused, img_feat)

    def __call__(self, batch: dict[str, jax.Array], train: bool = False) -> dict[str, jax.Array]:
        fused, bev, depth, cam_feat, img_feat = self.encode_with_bev(batch["images"], batch["intrinsics"], batch["extrinsics"],
                                                           model_target(self.cfg, batch), train)
        extra = {"bev_logits": self.bev_seg_head(bev, train)} if self.cfg.model.bev_seg_head else {}
        if depth is not None:
            extra["depth_logits"] = depth
        if self.cfg.model.heading_head:
            b, n, h, w, c = img_feat.shape
            head_in = {"fused": fused, "camera": cam_feat,
                       "image": img_feat.reshape(b, n * h, w, c)}  # the cameras' maps stacked as one
            extra["heading"] = self.heading_head(head_in[self.cfg.model.heading_head_input])
        if self.cfg.model.decoder_method == "gru":
            return {"points": self.trajectory_decoder(fused, train), **extra}
        logits, _ = self.trajectory_decoder(batch["tokens"][:, :-1], self.memory(fused, img_feat), None, train)
        return {"logits": logits, **extra}


def model_target(cfg: Config, batch: dict[str, jax.Array]) -> jax.Array:
    """The target the network reads: (B, 2) point, or (B, 3) point + parked heading
    (batch["target_yaw"], (B,)) when `model.target_shape` is "oriented" — the one place that
    says so, for training, validation and the planner (numpy in, numpy out)."""
    if cfg.model.target_shape == "oriented":
        xp = np if isinstance(batch["target"], np.ndarray) else jnp
        return xp.concatenate([batch["target"], xp.asarray(batch["target_yaw"], batch["target"].dtype)[:, None]],
                              axis=-1)
    return batch["target"]


def decoder_fields(cfg: Config) -> dict[str, Any]:
    """The fields of the `trajectory_decoder` submodule (to build it standalone, same params)."""
    m, d = cfg.model, cfg.data
    return dict(vocab_size=d.vocab_size, max_len=d.seq_len - 1,
                memory_len=m.memory_tokens,
                dim=m.tf_de_dim, heads=m.tf_de_heads, num_layers=m.tf_de_layers, ff=m.tf_de_ff,
                dropout=m.tf_de_dropout, embed_dropout=m.tf_de_embed_dropout, pad=d.pad, dtype=compute_dtype(cfg))


def dummy_batch(cfg: Config, batch_size: int = 1) -> dict[str, jax.Array]:
    """A batch of the documented shapes (zeros; identity camera matrices)."""
    d = cfg.data
    h, w = d.image_size
    n = 4
    return {
        "images": jnp.zeros((batch_size, n, h, w, 3), jnp.float32),
        "intrinsics": jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (batch_size, n, 3, 3)),
        "extrinsics": jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch_size, n, 4, 4)),
        "target": jnp.zeros((batch_size, 2), jnp.float32),
        "target_yaw": jnp.zeros((batch_size,), jnp.float32),
        "tokens": jnp.full((batch_size, d.seq_len), d.pad, jnp.int32).at[:, 0].set(d.bos),
        "points": jnp.zeros((batch_size, d.num_points, 2), jnp.float32),
        "num_points": jnp.zeros((batch_size,), jnp.int32),
    }


def _init(cfg: Config, rng: jax.Array, batch_size: int) -> dict[str, Any]:
    return ParkingModel(cfg).init({"params": rng}, dummy_batch(cfg, batch_size), train=False)


@functools.lru_cache(maxsize=8)
def _compiled_init(cfg: Config, batch_size: int, rng_aval):
    # Initialisation is ~one RNG program per parameter; XLA's CPU backend at its default
    # optimisation level takes minutes to compile those, and they run once. Level 0 compiles
    # several times faster and the init still runs in well under a second.
    lowered = jax.jit(_init, static_argnums=(0, 2)).lower(cfg, rng_aval, batch_size)
    return lowered.compile(compiler_options={"xla_backend_optimization_level": 0})


def init_variables(cfg: Config, rng: jax.Array, batch_size: int = 1) -> dict[str, Any]:
    """{'params': ..., 'batch_stats': ...} of a freshly initialised model. Jit-able (and
    `jax.eval_shape`-able: nothing is allocated then); called outside a trace it runs a cached
    compilation tuned for a fast compile."""
    if isinstance(rng, jax.core.Tracer):
        return _init(cfg, rng, batch_size)
    return _compiled_init(cfg, batch_size, jax.ShapeDtypeStruct(rng.shape, rng.dtype))(rng)


# ----------------------------------------------------------------------------------------------
# Planning: greedy decoding, de-tokenisation, Bézier smoothing, headings (docs/design.md §4.8)
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class PlanOutput:
    tokens: jax.Array  # (B, item_number·P) int32 greedy tokens after BOS; PAD after EOS
    raw_points: jax.Array  # (B, P, 2) de-tokenized metres; rows past num_valid repeat the last valid
    num_valid: jax.Array  # (B,) int32 valid points
    points: jax.Array  # (B, P, 2) Bézier-smoothed points (ego metres)
    headings: jax.Array  # (B, P) float32 radians: the negated tangent (the car reverses)


def greedy_decode(variables, cfg: Config, memory: jax.Array, use_cache: bool = True,
                  return_logits: bool = True) -> DecodeResult:
    """Greedy decoding of the trajectory tokens from decoder memory (B, S, E) (see
    `ParkingModel.memory`). `variables` is the whole model's; jit-able. `use_cache=False`
    re-runs the whole padded sequence every step (the reference's way)."""
    d = cfg.data
    return _td.greedy_decode(TrajectoryDecoder(**decoder_fields(cfg)), variables["params"]["trajectory_decoder"],
                             memory, bos=d.bos, eos=d.eos, max_tokens=d.item_number * d.num_points,
                             use_cache=use_cache, return_logits=return_logits)


def beam_decode(variables, cfg: Config, memory: jax.Array, beam_width: int, length_alpha: float = 1.0) -> DecodeResult:
    """Beam search over the trajectory tokens from decoder memory (B, S, E) with the KV cache
    (`trajectory_decoder.beam_decode`); `variables` is the whole model's; jit-able."""
    d = cfg.data
    return _td.beam_decode(TrajectoryDecoder(**decoder_fields(cfg)), variables["params"]["trajectory_decoder"],
                           memory, bos=d.bos, eos=d.eos, max_tokens=d.item_number * d.num_points,
                           beam_width=beam_width, length_alpha=length_alpha)


def tokens_to_points(tokens_bt: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array]:
    """Greedy tokens (B, item_number·P) → (points (B, P, 2) metres, num_valid (B,)): cut at the first
    special token (EOS, or a stray BOS/PAD) to whole points; rows past num_valid repeat the last
    valid point (zeros when there is none)."""
    d = cfg.data
    b, t = tokens_bt.shape
    special = tokens_bt >= d.token_nums
    first = jnp.where(jnp.any(special, axis=1), jnp.argmax(special, axis=1), t)
    num_valid = (first // d.item_number).astype(jnp.int32)
    pts = detokenize(tokens_bt.reshape(b, -1, d.item_number)[..., :2], d.token_nums, d.xy_max)
    p = pts.shape[1]
    last = jnp.take_along_axis(pts, jnp.maximum(num_valid - 1, 0)[:, None, None], axis=1)
    last = jnp.where((num_valid > 0)[:, None, None], last, 0.0)
    keep = jnp.arange(p)[None, :, None] < num_valid[:, None, None]
    return jnp.where(keep, pts, last), num_valid


def bezier_basis(num_points: int) -> np.ndarray:
    """(P + 1, P, P) Bernstein weights: [n, s, i] is control point i's weight at sample s
    (t = linspace(0, 1, P)) of the degree-(n−1) curve through n control points (row 0: none)."""
    t = np.linspace(0.0, 1.0, num_points)
    basis = np.zeros((num_points + 1, num_points, num_points))
    for n in range(1, num_points + 1):
        for i in range(n):
            basis[n, :, i] = math.comb(n - 1, i) * t ** i * (1 - t) ** (n - 1 - i)
    return basis.astype(np.float32)


def bezier_smooth(points_bp2: jax.Array, num_valid_b: jax.Array) -> jax.Array:
    """One Bézier curve with the first num_valid points as control points, sampled at P points."""
    basis = jnp.asarray(bezier_basis(points_bp2.shape[1]))[num_valid_b]  # (B, P, P)
    return jnp.einsum("bsi,bic->bsc", basis, points_bp2, precision="highest")


def headings(points_bp2: jax.Array) -> jax.Array:
    """Per-point heading (B, P) radians = angle of the negated tangent, the tangent by the
    five-point central difference (−p[i+2] + 8p[i+1] − 8p[i−1] + p[i−2]) / 12, the ends extended
    by point reflection (p[−k] = 2p[0] − p[k]); a zero tangent gives heading 0."""
    p = points_bp2
    head = 2 * p[:, :1] - p[:, 2:0:-1]
    tail = 2 * p[:, -1:] - p[:, -2:-4:-1]
    e = jnp.concatenate([head, p, tail], axis=1)
    tangent = (-e[:, 4:] + 8 * e[:, 3:-1] - 8 * e[:, 1:-3] + e[:, :-4]) / 12.0
    tx, ty = tangent[..., 0], tangent[..., 1]
    flat = (jnp.abs(tx) + jnp.abs(ty)) < 1e-9
    return jnp.where(flat, 0.0, jnp.arctan2(-ty, -tx)).astype(jnp.float32)


def make_plan_fn(cfg: Config, use_cache: bool = True, beam_width: int = 1, beam_length_alpha: float = 1.0):
    """A jitted `plan(variables, images, intrinsics, extrinsics, target) -> PlanOutput` (eval mode).

    `beam_width` > 1 decodes the tokens by beam search (`trajectory_decoder.beam_decode`, with the
    KV cache, final scores divided by length^`beam_length_alpha`) instead of greedily; the
    closed-loop planner passes `eval.beam_width` and `eval.beam_length_alpha`.

    `target` is (B, 2) ego metres, or (B, 3) with the parked heading for `target_shape: oriented`.
    One function per network (cfg.model and the token settings of cfg.data) and process: the
    planners of one process — a closed-loop learning round's roll-outs, its evaluations, the
    held-out evaluation — share its compilations instead of compiling the same program again."""
    # the network reads cfg.model and cfg.data only; where the data lies and how it is loaded
    # change nothing it computes
    key = (cfg.model, dataclasses.replace(cfg.data, **{k: getattr(DataConfig, k) for k in DATA_LOADER_FIELDS}),
           use_cache, int(beam_width), float(beam_length_alpha))
    if key not in _PLAN_FNS:
        _PLAN_FNS[key] = _plan_fn(cfg, *key[2:])
        while len(_PLAN_FNS) > 8:
            _PLAN_FNS.pop(next(iter(_PLAN_FNS)))
    return _PLAN_FNS[key]


_PLAN_FNS: dict = {}


def _plan_fn(cfg: Config, use_cache: bool, beam_width: int, beam_length_alpha: float):
    model = ParkingModel(cfg)
    p = cfg.data.num_points

    def plan(variables, images, intrinsics, extrinsics, target) -> PlanOutput:
        if cfg.model.decoder_method == "gru":
            fused = model.apply(variables, images, intrinsics, extrinsics, target, method=ParkingModel.encode)
            raw = model.apply(variables, fused, method=lambda mdl, f: mdl.trajectory_decoder(f, False))
            b = raw.shape[0]
            tokens = jnp.full((b, cfg.data.item_number * p), cfg.data.pad, jnp.int32)
            num_valid = jnp.full((b,), p, jnp.int32)
        else:
            memory = model.apply(variables, images, intrinsics, extrinsics, target, method=ParkingModel.encode_memory)
            if beam_width > 1:
                tokens = beam_decode(variables, cfg, memory, beam_width, beam_length_alpha).tokens
            else:
                tokens = greedy_decode(variables, cfg, memory, use_cache, return_logits=False).tokens
            raw, num_valid = tokens_to_points(tokens, cfg)
        smooth = bezier_smooth(raw.astype(jnp.float32), num_valid)
        return PlanOutput(tokens, raw.astype(jnp.float32), num_valid, smooth, headings(smooth))

    return jax.jit(plan)
