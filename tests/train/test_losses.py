"""The token loss with soft labels, the heading and depth losses, against values worked out by hand."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jparking.config import Config, ConfigError, from_dict, load_config
from jparking.models import ParkingModel, init_variables
from jparking.models.parking_model import dummy_batch
from jparking.train.losses import (depth_per_sample, heading_per_sample, loss_terms, objective_of, per_sample_loss,
                                   soft_token_targets)

ROOT = Path(__file__).resolve().parents[2]


def test_soft_targets_are_a_gaussian_over_coordinate_bins():
    # vocabulary of 6: coordinate bins 0..3, then two special tokens
    q = np.asarray(soft_token_targets(jnp.array([1, 4]), vocab=6, token_nums=4, sigma=1.0))
    w = [math.exp(-0.5), 1.0, math.exp(-0.5), math.exp(-2.0)]
    np.testing.assert_allclose(q[0], [x / sum(w) for x in w] + [0.0, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(q[1], [0, 0, 0, 0, 1, 0])
    # mixed with the one-hot: the exact bin keeps 1 − mix of the mass on top of its share
    half = np.asarray(soft_token_targets(jnp.array([1]), vocab=6, token_nums=4, sigma=1.0, mix=0.25))
    np.testing.assert_allclose(half[0], 0.25 * q[0] + [0, 0.75, 0, 0, 0, 0], rtol=1e-6)


def test_soft_label_loss_is_the_cross_entropy_against_them():
    cfg = Config()
    vocab, pad = cfg.data.vocab_size, cfg.data.pad
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(1, 4, vocab)).astype(np.float32)
    # the decoder's targets are tokens[:, 1:-1]: two coordinates, EOS, one PAD
    tokens = np.array([[cfg.data.bos, 600, 30, cfg.data.eos, pad, pad]], np.int32)
    batch, out = {"tokens": jnp.asarray(tokens)}, {"logits": jnp.asarray(logits)}
    total, weight = per_sample_loss(cfg, out, batch, label_sigma=2.0, label_mix=0.5)

    logp = logits[0] - np.log(np.sum(np.exp(logits[0].astype(np.float64)), axis=-1, keepdims=True))
    expected = 0.0
    for pos, t in enumerate([600, 30]):
        k = np.arange(cfg.data.token_nums)
        q = np.exp(-0.5 * ((k - t) / 2.0) ** 2)
        expected -= 0.5 * np.sum(q / q.sum() * logp[pos, : cfg.data.token_nums]) + 0.5 * logp[pos, t]
    expected -= logp[2, cfg.data.eos]
    assert float(weight[0]) == 3.0
    np.testing.assert_allclose(float(total[0]), expected, rtol=1e-5)
    # and σ = 0 is the reference's one-hot cross-entropy
    hard, _ = per_sample_loss(cfg, out, batch)
    np.testing.assert_allclose(float(hard[0]), -(logp[0, 600] + logp[1, 30] + logp[2, cfg.data.eos]),
                               rtol=1e-5)


def test_input_token_noise_moves_coordinates_only():
    import jax

    from jparking.train.losses import perturb_input_tokens

    cfg = Config()
    row = [cfg.data.bos] + [600, 3] * 200 + [cfg.data.eos, cfg.data.pad]
    tokens = jnp.asarray([row] * 50, jnp.int32)
    moved = np.asarray(perturb_input_tokens(tokens, jax.random.key(0), 3.0, cfg.data.token_nums))
    tokens = np.asarray(tokens)
    special = tokens >= cfg.data.token_nums
    np.testing.assert_array_equal(moved[special], tokens[special])
    assert moved.min() >= 0 and moved[~special].max() < cfg.data.token_nums  # clipped at bin 0
    shift = (moved - tokens)[:, 1:-2:2]  # the tokens at 600, far from either end
    assert np.all(shift == np.round(shift)) and abs(shift.mean()) < 0.1 and 2.9 < shift.std() < 3.1


def test_heading_loss_and_angle_error_by_hand():
    """The heading head's squared error and angle error against a hand computation: a prediction
    of (0, 2) for a parked heading of 90° is 1 off in sin, at 0°; (1, 0) for −170° is 170° off,
    squared error (1 − cos 170°)² + sin² 170°; (−1, −1e-6), at −180°, for 179° wraps to 1° off."""
    yaw = np.radians([90.0, -170.0, 179.0]).astype(np.float32)
    pred = np.array([[0.0, 2.0], [1.0, 0.0], [-1.0, -1e-6]], np.float32)
    se, err = heading_per_sample({"heading": jnp.asarray(pred)}, {"target_yaw": jnp.asarray(yaw)})
    c, s = math.cos(math.radians(-170.0)), math.sin(math.radians(-170.0))
    np.testing.assert_allclose(np.asarray(se)[:2], [1.0, (1.0 - c) ** 2 + s ** 2], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(err), [0.0, 170.0, 1.0], atol=1e-3)


def test_axial_heading_loss_by_hand():
    """The camera head's axis: a parked heading ψ and ψ + 180° are the same axis (cos 2ψ, sin 2ψ).
    For 90° and −90° the axis is (−1, 0): a prediction of (−1, 0) is exact for both; for 0° the
    axis is (1, 0), and (0, 1) is 1 off in each of cos and sin (squared error 2) and 90° off in
    the doubled angle, so 45° off as an axis; (1, 0) for 170° (the axis of −10°) is 20° off
    doubled, 10° as an axis."""
    yaw = np.radians([90.0, -90.0, 0.0, 170.0]).astype(np.float32)
    pred = np.array([[-1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [1.0, 0.0]], np.float32)
    se, err = heading_per_sample({"heading": jnp.asarray(pred)}, {"target_yaw": jnp.asarray(yaw)}, axial=True)
    c, s = math.cos(math.radians(340.0)), math.sin(math.radians(340.0))
    np.testing.assert_allclose(np.asarray(se), [0.0, 0.0, 2.0, (1.0 - c) ** 2 + s ** 2], atol=1e-5)
    np.testing.assert_allclose(np.asarray(err), [0.0, 0.0, 45.0, 10.0], atol=1e-3)
    # the objective of a camera head scores the axis: heading_weight × the mean axial error
    cfg = from_dict({"model": {"heading_head": True, "heading_head_input": "camera"}, "train": {"heading_weight": 0.5}})
    tokens = np.full((4, 8), cfg.data.pad, np.int32)  # no token scored: the objective is the heading term
    batch = {"target_yaw": jnp.asarray(yaw), "tokens": jnp.asarray(tokens)}
    out = {"heading": jnp.asarray(pred), "logits": jnp.zeros((4, 7, cfg.data.vocab_size))}
    terms = loss_terms(cfg, out, batch)
    np.testing.assert_allclose(float(terms["heading_loss"]), np.mean(np.asarray(se)), rtol=1e-5)
    np.testing.assert_allclose(float(terms["loss"]), 0.5 * np.mean(np.asarray(se)), rtol=1e-5)


def test_depth_loss_by_hand():
    """d_bound (1, 4, 1): bins at 1, 2, 3 m. True depths 2.2 m (bin 1), 0.6 m (bin 0: 0.6 rounds
    to it), 0 (sky: not scored), 3.6 m (bin 3: beyond the last, not scored); the first sample's
    two scored cells with logits (0, ln 2, 0) and (ln 3, 0, 0), the second's one cell (0, 0, 5)."""
    cfg = from_dict({"model": {"d_bound": [1.0, 4.0, 1.0], "use_depth_distribution": True},
                     "train": {"depth_weight": 0.5}})
    depth = np.array([[[2.2, 0.6]], [[0.0, 3.6]], [[1.9, 0.0]]], np.float32)[:, None]  # (B, N, h, w)
    logits = np.zeros((3, 1, 1, 2, 3), np.float32)
    logits[0, 0, 0, 0] = [0, math.log(2), 0]
    logits[0, 0, 0, 1] = [math.log(3), 0, 0]
    logits[2, 0, 0, 0] = [0, 0, 5]
    out = {"depth_logits": jnp.asarray(logits)}
    total, cells, near = depth_per_sample(cfg, out, {"depth_gt": jnp.asarray(depth)})
    first = -math.log(2 / 4) - math.log(3 / 5)  # softmax (1, 2, 1)/4 at bin 1; (3, 1, 1)/5 at bin 0
    third = -math.log(1 / (2 + math.exp(5)))  # bin 1 (1.9 m) against a peak at bin 2: within one
    np.testing.assert_allclose(np.asarray(total), [first, 0.0, third], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(cells), [2, 0, 1])
    np.testing.assert_array_equal(np.asarray(near), [2, 0, 1])
    # the objective adds depth_weight × the mean over the batch's scored cells
    tokens = np.full((3, 8), cfg.data.pad, np.int32)
    batch = {"depth_gt": jnp.asarray(depth), "tokens": jnp.asarray(tokens)}
    terms = loss_terms(cfg, {**out, "logits": jnp.zeros((3, 7, cfg.data.vocab_size))}, batch)
    np.testing.assert_allclose(float(terms["depth_loss"]), (first + third) / 3, rtol=1e-5)
    np.testing.assert_allclose(float(terms["loss"]), 0.5 * (first + third) / 3, rtol=1e-5)


def test_planning_weight_scales_the_token_loss_and_objective_of_sums_the_terms():
    """planning_weight w: the objective is w × the token cross-entropy + depth_weight × the depth
    loss. One sample, one scored token (uniform logits over the vocabulary: ln V) and one depth
    cell (logits (0, ln 2, 0) at bin 1: −ln ½)."""
    base = {"model": {"d_bound": [1.0, 4.0, 1.0], "use_depth_distribution": True}}
    for w in (1.0, 0.25, 0.0):
        cfg = from_dict({**base, "train": {"depth_weight": 0.5, "planning_weight": w}})
        vocab = cfg.data.vocab_size
        tokens = np.full((1, 8), cfg.data.pad, np.int32)
        tokens[0, 1] = 7  # the one scored target (logits position 0)
        logits = np.zeros((1, 1, 1, 1, 3), np.float32)
        logits[..., 1] = math.log(2)
        out = {"logits": jnp.zeros((1, 7, vocab)), "depth_logits": jnp.asarray(logits)}
        batch = {"tokens": jnp.asarray(tokens), "depth_gt": jnp.full((1, 1, 1, 1), 2.0, jnp.float32)}
        terms = loss_terms(cfg, out, batch)
        token, depth = math.log(vocab), -math.log(0.5)
        np.testing.assert_allclose(float(terms["loss"]), w * token + 0.5 * depth, rtol=1e-5)
        np.testing.assert_allclose(objective_of(cfg, {"loss": token, "depth_loss": depth}), w * token + 0.5 * depth,
                                   rtol=1e-12)


def test_planning_weight_zero_trains_the_camera_path_alone():
    """With planning_weight 0 and the heading head on the camera map, the objective's gradient is
    exactly zero for the target's encoder, the fusion and the decoder, and not for the camera path
    (the lift-splat and the camera map's encoder, which the head reads) or the head; with
    planning_weight 1 the decoder's is not. Random images, tokens and heading."""
    rng = np.random.default_rng(0)
    grads = {}
    for w in (0.0, 1.0):
        cfg = load_config(ROOT / "configs" / "tiny.yaml", ["model.heading_head=true", "train.heading_weight=1.0",
                                                           "model.heading_head_input=camera", f"train.planning_weight={w}"])
        d = cfg.data
        batch = dummy_batch(cfg, 2)
        h, wd = d.image_size
        tokens = rng.integers(0, d.token_nums, (2, d.seq_len)).astype(np.int32)
        tokens[:, 0] = d.bos
        batch = {**batch, "images": jnp.asarray(rng.uniform(-1, 1, (2, 4, h, wd, 3)), jnp.float32),
                 "target": jnp.asarray([[-4.0, 2.0], [-3.0, -1.0]], jnp.float32), "tokens": jnp.asarray(tokens),
                 "target_yaw": jnp.asarray([0.3, -1.2], jnp.float32)}
        variables = init_variables(cfg, jax.random.key(1), 1)

        def objective(params, cfg=cfg, variables=variables, batch=batch):
            out = ParkingModel(cfg).apply({**variables, "params": params}, batch, train=False)
            return loss_terms(cfg, out, batch)["loss"]

        g = jax.jit(jax.grad(objective))(variables["params"])
        grads[w] = {k: max(float(np.abs(np.asarray(x)).max()) for x in jax.tree.leaves(t)) for k, t in g.items()}
    for module in ("lss_bev_model", "image_res_encoder", "heading_head"):
        assert grads[0.0][module] > 0, (module, grads[0.0])
    for module in ("target_res_encoder", "bev_query", "trajectory_decoder"):
        assert grads[0.0][module] == 0.0, (module, grads[0.0])
    assert grads[1.0]["trajectory_decoder"] > 0 and grads[1.0]["bev_query"] > 0


def test_planning_weight_zero_needs_an_auxiliary_loss():
    with pytest.raises(ConfigError, match="train.planning_weight = 0"):
        from_dict({"train": {"planning_weight": 0.0}})
    with pytest.raises(ConfigError, match="planning_weight"):
        from_dict({"train": {"planning_weight": -1.0}})
    cfg = from_dict({"model": {"use_depth_distribution": True}, "train": {"planning_weight": 0.0, "depth_weight": 1.0}})
    assert cfg.train.planning_weight == 0.0
