"""Losses and the reference's teacher-forced predictions (docs/design.md §4.7, §4.9, §6).

Token loss: the decoder reads tokens[:, :-1] (T−1 = 62 positions); logits at the first T−2 = 61
positions are scored against tokens[:, 1:-1] with cross-entropy averaged over non-PAD targets
(PyTorch `CrossEntropyLoss(ignore_index=PAD)`). GRU loss: mean squared error of the 30 points
against the ground truth (padded by repeating the last point).

BEV segmentation loss (`model.bev_seg_head`): cross-entropy of the head's per-cell logits against
the frame's bev_gt labels, a weighted mean over all cells of the batch with the weight
`train.bev_seg_class_weights[label]` of each cell (PyTorch `CrossEntropyLoss(weight=...)`);
the objective is token (or GRU) loss + `train.bev_seg_weight` × that.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jparking.config import Config
from jparking.tokens import detokenize


def per_sample_loss(cfg: Config, out: dict, batch: dict) -> tuple[jax.Array, jax.Array]:
    """(loss sum (B,), weight (B,)): per-sample summed loss and its count of scored items."""
    if cfg.model.decoder_method == "gru":
        se = jnp.sum(jnp.square(out["points"].astype(jnp.float32) - batch["points"]), axis=(1, 2))
        n = out["points"].shape[1] * out["points"].shape[2]
        return se, jnp.full(se.shape, n, jnp.float32)
    target = batch["tokens"][:, 1:-1]
    logits = out["logits"][:, : target.shape[1]].astype(jnp.float32)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, target)
    keep = (target != cfg.data.pad).astype(jnp.float32)
    return jnp.sum(ce * keep, axis=1), jnp.sum(keep, axis=1)


def bev_seg_per_sample(cfg: Config, out: dict, batch: dict) -> tuple[jax.Array, jax.Array]:
    """(weighted cross-entropy sum (B,), class-weight sum (B,)) over each sample's BEV cells."""
    labels = batch["bev_gt"]
    ce = optax.softmax_cross_entropy_with_integer_labels(out["bev_logits"].astype(jnp.float32), labels)
    w = jnp.asarray(cfg.train.bev_seg_class_weights, jnp.float32)[labels]
    return jnp.sum(ce * w, axis=(1, 2)), jnp.sum(w, axis=(1, 2))


def loss_terms(cfg: Config, out: dict, batch: dict) -> dict[str, jax.Array]:
    """{'loss': the objective, and with the BEV head 'bev_seg_loss' (unweighted by bev_seg_weight)}."""
    total, weight = per_sample_loss(cfg, out, batch)
    loss = jnp.sum(total) / jnp.maximum(jnp.sum(weight), 1.0)
    if not cfg.model.bev_seg_head:
        return {"loss": loss}
    seg_total, seg_weight = bev_seg_per_sample(cfg, out, batch)
    seg = jnp.sum(seg_total) / jnp.maximum(jnp.sum(seg_weight), 1e-9)
    return {"loss": loss + cfg.train.bev_seg_weight * seg, "bev_seg_loss": seg}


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
