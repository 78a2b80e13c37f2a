"""Losses and the reference's teacher-forced predictions (docs/design.md §4.7, §4.9, §6).

Token loss: the decoder reads tokens[:, :-1] (T−1 = 62 positions); logits at the first T−2 = 61
positions are scored against tokens[:, 1:-1] with cross-entropy averaged over non-PAD targets
(PyTorch `CrossEntropyLoss(ignore_index=PAD)`). With `train.token_label_sigma` = σ > 0 the
training objective scores each coordinate target t against (1 − ε)·one-hot(t) + ε·g instead of
the one-hot, g a Gaussian over the coordinate bins, g(k) ∝ exp(−(k − t)² / 2σ²) for
k < token_nums (0 elsewhere), ε = `train.token_label_mix`: a plan a bin off then costs less than
one metres away. Special targets (EOS) stay one-hot, and validation reports the plain
cross-entropy either way. GRU loss: mean squared error of the 30 points
against the ground truth (padded by repeating the last point).

BEV segmentation loss (`model.bev_seg_head`): cross-entropy of the head's per-cell logits against
the frame's bev_gt labels, a weighted mean over all cells of the batch with the weight
`train.bev_seg_class_weights[label]` of each cell (PyTorch `CrossEntropyLoss(weight=...)`);
the objective is token (or GRU) loss + `train.bev_seg_weight` × that.

Depth loss (`train.depth_weight` > 0, with `model.use_depth_distribution`): for every camera
feature cell whose ray meets a surface at true depth d (batch `depth_gt`, metres; 0: none) with
k = round((d − d_min) / d_step) a bin of `model.d_bound` (0 ≤ k < D), the cross-entropy of the
lift's D depth logits against k, averaged over those cells of the batch; the objective adds
`train.depth_weight` × that. Cells beyond the last bin or seeing the sky are not scored.

Heading loss (`model.heading_head`): ‖h − (cos ψ, sin ψ)‖² of the head's output h and the
parked heading ψ in the ego frame (`target_yaw`), averaged over the batch; the objective adds
`train.heading_weight` × that. With `model.heading_head_input: camera` the head predicts the
slot's axis: ‖h − (cos 2ψ, sin 2ψ)‖², and its angle error is half that of the doubled angle.

The objective: `train.planning_weight` × the token (or GRU) loss + the weighted auxiliary losses
above; planning_weight 0 trains the auxiliary heads alone (`objective_of` gives the same sum of
validation figures).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jparking.config import Config
from jparking.tokens import detokenize


def soft_token_targets(target: jax.Array, vocab: int, token_nums: int, sigma: float,
                       mix: float = 1.0) -> jax.Array:
    """(..., vocab) target distributions: for a coordinate target (< token_nums) the one-hot
    mixed with weight `mix` of a Gaussian of σ bins over the coordinate bins around it, for a
    special token its one-hot."""
    bins = jnp.arange(vocab)
    dist = (bins - target[..., None]).astype(jnp.float32)
    gauss = jnp.where(bins < token_nums, jnp.exp(-0.5 * jnp.square(dist / sigma)), 0.0)
    gauss = gauss / jnp.sum(gauss, axis=-1, keepdims=True)
    hot = jax.nn.one_hot(target, vocab)
    return jnp.where((target < token_nums)[..., None], (1.0 - mix) * hot + mix * gauss, hot)


def perturb_input_tokens(tokens: jax.Array, key: jax.Array, sigma: float, token_nums: int) -> jax.Array:
    """The decoder's input tokens with every coordinate token moved by round(σ·N(0, 1)) bins
    (clipped to the coordinate bins); special tokens unchanged. Training on such inputs against
    the exact targets teaches the decoder to steer a slightly wrong prefix back to the path, as
    it must when it reads its own greedy tokens."""
    shift = jnp.round(sigma * jax.random.normal(key, tokens.shape)).astype(tokens.dtype)
    moved = jnp.clip(tokens + shift, 0, token_nums - 1)
    return jnp.where(tokens < token_nums, moved, tokens)


def per_sample_loss(cfg: Config, out: dict, batch: dict, label_sigma: float = 0.0,
                    label_mix: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """(loss sum (B,), weight (B,)): per-sample summed loss and its count of scored items;
    `label_sigma` > 0 scores coordinate tokens against `soft_token_targets`."""
    if cfg.model.decoder_method == "gru":
        se = jnp.sum(jnp.square(out["points"].astype(jnp.float32) - batch["points"]), axis=(1, 2))
        n = out["points"].shape[1] * out["points"].shape[2]
        return se, jnp.full(se.shape, n, jnp.float32)
    target = batch["tokens"][:, 1:-1]
    logits = out["logits"][:, : target.shape[1]].astype(jnp.float32)
    if label_sigma > 0:
        soft = soft_token_targets(target, logits.shape[-1], cfg.data.token_nums, label_sigma, label_mix)
        ce = optax.softmax_cross_entropy(logits, soft)
    else:
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, target)
    keep = (target != cfg.data.pad).astype(jnp.float32)
    return jnp.sum(ce * keep, axis=1), jnp.sum(keep, axis=1)


def bev_seg_per_sample(cfg: Config, out: dict, batch: dict) -> tuple[jax.Array, jax.Array]:
    """(weighted cross-entropy sum (B,), class-weight sum (B,)) over each sample's BEV cells."""
    labels = batch["bev_gt"]
    ce = optax.softmax_cross_entropy_with_integer_labels(out["bev_logits"].astype(jnp.float32), labels)
    w = jnp.asarray(cfg.train.bev_seg_class_weights, jnp.float32)[labels]
    return jnp.sum(ce * w, axis=(1, 2)), jnp.sum(w, axis=(1, 2))


def heading_per_sample(out: dict, batch: dict, axial: bool = False) -> tuple[jax.Array, jax.Array]:
    """(squared error (B,) of the heading head's (cos, sin) against the parked heading's, the
    angle between the two (B,) in degrees). `axial`: against the axis (cos 2ψ, sin 2ψ), a heading
    and its opposite alike, with the angle error that of the axes (half the doubled angle's)."""
    factor = 2.0 if axial else 1.0
    angle = factor * batch["target_yaw"].astype(jnp.float32)
    pred = out["heading"].astype(jnp.float32)
    se = jnp.square(pred[:, 0] - jnp.cos(angle)) + jnp.square(pred[:, 1] - jnp.sin(angle))
    diff = jnp.arctan2(pred[:, 1], pred[:, 0]) - angle
    return se, jnp.degrees(jnp.abs(jnp.arctan2(jnp.sin(diff), jnp.cos(diff)))) / factor


def heading_axial(cfg: Config) -> bool:
    """Whether the heading head predicts the slot's axis (it reads the camera path only)."""
    return cfg.model.heading_head_input in ("camera", "image")


def depth_bins_of(cfg: Config, depth_m: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(bin index k, whether it is scored) of true depths (metres, 0: none) on `model.d_bound`."""
    lo, _, step = cfg.model.d_bound
    k = jnp.round((depth_m - lo) / step).astype(jnp.int32)
    scored = (depth_m > 0) & (k >= 0) & (k < cfg.model.depth_bins)
    return jnp.clip(k, 0, cfg.model.depth_bins - 1), scored


def depth_per_sample(cfg: Config, out: dict, batch: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(cross-entropy sum (B,), scored cells (B,), cells whose most likely bin is within one of
    the true one (B,)) of the depth logits against `depth_gt`."""
    k, scored = depth_bins_of(cfg, batch["depth_gt"].astype(jnp.float32))
    logits = out["depth_logits"].astype(jnp.float32)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, k)
    w = scored.astype(jnp.float32)
    near = (jnp.abs(jnp.argmax(logits, axis=-1) - k) <= 1).astype(jnp.float32)
    axes = tuple(range(1, k.ndim))
    return jnp.sum(ce * w, axis=axes), jnp.sum(w, axis=axes), jnp.sum(near * w, axis=axes)


def loss_terms(cfg: Config, out: dict, batch: dict) -> dict[str, jax.Array]:
    """{'loss': the training objective, and with the BEV head 'bev_seg_loss' (unweighted by
    bev_seg_weight), with the depth loss 'depth_loss' (unweighted by depth_weight), with the
    heading head 'heading_loss' (unweighted by heading_weight)}."""
    total, weight = per_sample_loss(cfg, out, batch, cfg.train.token_label_sigma, cfg.train.token_label_mix)
    terms = {"loss": cfg.train.planning_weight * jnp.sum(total) / jnp.maximum(jnp.sum(weight), 1.0)}
    if cfg.model.bev_seg_head:
        seg_total, seg_weight = bev_seg_per_sample(cfg, out, batch)
        terms["bev_seg_loss"] = jnp.sum(seg_total) / jnp.maximum(jnp.sum(seg_weight), 1e-9)
        terms["loss"] = terms["loss"] + cfg.train.bev_seg_weight * terms["bev_seg_loss"]
    if cfg.train.depth_weight > 0:
        depth_total, depth_count, _ = depth_per_sample(cfg, out, batch)
        terms["depth_loss"] = jnp.sum(depth_total) / jnp.maximum(jnp.sum(depth_count), 1.0)
        terms["loss"] = terms["loss"] + cfg.train.depth_weight * terms["depth_loss"]
    if cfg.model.heading_head:
        terms["heading_loss"] = jnp.mean(heading_per_sample(out, batch, heading_axial(cfg))[0])
        terms["loss"] = terms["loss"] + cfg.train.heading_weight * terms["heading_loss"]
    return terms


def objective_of(cfg: Config, figures: dict) -> float:
    """The training objective from its terms' values (validation's figures: 'loss' the plain
    planning loss, and 'bev_seg_loss', 'depth_loss', 'heading_loss' where the run has them)."""
    t = cfg.train
    return (t.planning_weight * figures["loss"] + t.bev_seg_weight * figures.get("bev_seg_loss", 0.0)
            + t.depth_weight * figures.get("depth_loss", 0.0) + t.heading_weight * figures.get("heading_loss", 0.0))


def loss_fn(cfg: Config, out: dict, batch: dict) -> jax.Array:
    return loss_terms(cfg, out, batch)["loss"]


def teacher_forced_points(cfg: Config, out: dict, batch: dict):
    """The reference's open-loop prediction: argmax of the teacher-forced logits, de-tokenized.

    Returns pred (B, P, 2), gt (B, P, 2), num_valid (B,): the leading points whose predicted and
    ground-truth tokens are all below BOS.
    """
    d = cfg.data
    p, items = d.num_points, d.item_number
    gt_tok = batch["tokens"][:, 1:1 + items * p].reshape(-1, p, items)
    if cfg.model.decoder_method == "gru":
        pred = out["points"].astype(jnp.float32)
        gt = batch["points"]
        return pred, gt, batch["num_points"]
    pred_tok = jnp.argmax(out["logits"][:, : items * p], axis=-1).reshape(-1, p, items)
    ok = jnp.all((pred_tok < d.bos) & (gt_tok < d.bos), axis=-1)
    num_valid = jnp.sum(jnp.cumprod(ok.astype(jnp.int32), axis=1), axis=1)
    pred = detokenize(pred_tok[..., :2], d.token_nums, d.xy_max)
    gt = detokenize(gt_tok[..., :2], d.token_nums, d.xy_max)
    return pred, gt, num_valid
