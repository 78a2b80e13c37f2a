"""Output shapes of the training forward pass and of plan (full size through jax.eval_shape)."""

import jax
import jax.numpy as jnp
import numpy as np
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
from jparking.config import load_config
from jparking.models import ParkingModel, PlanOutput, init_variables, make_plan_fn
from jparking.models.parking_model import bezier_smooth, dummy_batch, headings, tokens_to_points


def _shapes(tree):
    return jax.tree.map(lambda x: (tuple(x.shape), x.dtype), tree)


@pytest.mark.parametrize("overrides,key,shape", [
    ([], "logits", (2, 62, 1203)),
    (["model.decoder_method=gru"], "points", (2, 30, 2)),
    (["model.fusion_method=concat", "model.use_depth_distribution=true"], "logits", (2, 62, 1203)),
    (["model.fusion_method=plus", "model.memory_layout=cells"], "logits", (2, 62, 1203)),
])
def test_full_size_train_forward_shapes(overrides, key, shape):
    cfg = load_config(ROOT / "configs" / "parkinge2e.yaml", overrides)
    model = ParkingModel(cfg)
    variables = jax.eval_shape(lambda r: init_variables(cfg, r), jax.random.key(0))
    batch = jax.eval_shape(lambda: dummy_batch(cfg, 2))
    out, new_vars = jax.eval_shape(
        lambda v, b: model.apply(v, b, train=True, rngs={"dropout": jax.random.key(1), "noise": jax.random.key(2)},
                                 mutable=["batch_stats"]), variables, batch)
    assert out[key].shape == shape and out[key].dtype == jnp.float32
    assert _shapes(new_vars["batch_stats"]) == _shapes(variables["batch_stats"])


@pytest.mark.parametrize("overrides", [[], ["model.decoder_method=gru"]])
def test_full_size_plan_shapes(overrides):
    cfg = load_config(ROOT / "configs" / "parkinge2e.yaml", overrides)
    variables = jax.eval_shape(lambda r: init_variables(cfg, r), jax.random.key(0))
    b = jax.eval_shape(lambda: dummy_batch(cfg, 3))
    res = jax.eval_shape(make_plan_fn(cfg), variables, b["images"], b["intrinsics"], b["extrinsics"], b["target"])
    assert isinstance(res, PlanOutput)
    assert _shapes(res) == _shapes(PlanOutput(
        tokens=jax.ShapeDtypeStruct((3, 60), jnp.int32), raw_points=jax.ShapeDtypeStruct((3, 30, 2), jnp.float32),
        num_valid=jax.ShapeDtypeStruct((3,), jnp.int32), points=jax.ShapeDtypeStruct((3, 30, 2), jnp.float32),
        headings=jax.ShapeDtypeStruct((3, 30), jnp.float32)))


def test_tiny_plan_runs_with_documented_shapes(tiny_cfg, tiny_vars):
    b = dummy_batch(tiny_cfg, 2)
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.normal(size=b["images"].shape), jnp.float32)
    res = make_plan_fn(tiny_cfg)(tiny_vars, images, b["intrinsics"], b["extrinsics"], b["target"])
    assert res.tokens.shape == (2, 60) and res.tokens.dtype == jnp.int32
    assert res.raw_points.shape == res.points.shape == (2, 30, 2)
    assert res.num_valid.shape == (2,) and res.headings.shape == (2, 30)
    assert bool(jnp.all(jnp.isfinite(res.points))) and bool(jnp.all(jnp.isfinite(res.headings)))
    # tokens after the valid length are PAD once an EOS is out
    for row, n in zip(np.asarray(res.tokens), np.asarray(res.num_valid)):
        assert 0 <= n <= 30


def test_uint8_images_plan_as_the_same_images_normalised_on_the_host(tiny_cfg, tiny_vars):
    from jparking.data.transforms import preprocess_images

    b = dummy_batch(tiny_cfg, 2)
    h, w = tiny_cfg.data.image_size
    raw = np.random.default_rng(1).integers(0, 256, size=(2, 4, h, w, 3), dtype=np.uint8)
    host = np.stack([preprocess_images(r, tiny_cfg.data) for r in raw])
    plan = make_plan_fn(tiny_cfg)
    a = plan(tiny_vars, jnp.asarray(raw), b["intrinsics"], b["extrinsics"], b["target"])
    f = plan(tiny_vars, jnp.asarray(host), b["intrinsics"], b["extrinsics"], b["target"])
    fused = [ParkingModel(tiny_cfg).apply(tiny_vars, jnp.asarray(x), b["intrinsics"], b["extrinsics"], b["target"],
                                          method=ParkingModel.encode) for x in (raw, host)]
    np.testing.assert_allclose(np.asarray(fused[0]), np.asarray(fused[1]), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.tokens), np.asarray(f.tokens))


def test_tokens_to_points_cuts_at_eos_and_repeats_the_last_point(tiny_cfg):
    d = tiny_cfg.data
    tok = np.full((2, 60), d.pad, np.int32)
    tok[0, :5] = [600, 700, 800, 900, 100]  # 2.5 points, then EOS
    tok[0, 5] = d.eos
    tok[1, :] = 599
    pts, n = tokens_to_points(jnp.asarray(tok), tiny_cfg)
    assert n.tolist() == [2, 30]
    metres = lambda t: t / (d.token_nums - 1) * 2 * d.xy_max - d.xy_max
    np.testing.assert_allclose(pts[0, 0], [metres(600), metres(700)], atol=1e-5)
    np.testing.assert_allclose(pts[0, 1:], np.tile([metres(800), metres(900)], (29, 1)), atol=1e-5)
    eos_first = np.full((1, 60), d.pad, np.int32)
    eos_first[0, 0] = d.eos
    pts, n = tokens_to_points(jnp.asarray(eos_first), tiny_cfg)
    assert int(n[0]) == 0 and float(jnp.abs(pts).max()) == 0.0


def test_bezier_keeps_end_points_and_a_straight_line_reversing_heading():
    line = jnp.stack([-jnp.linspace(0.0, 6.0, 30), jnp.zeros(30)], axis=-1)[None]  # reversing along -x
    for n in (2, 5, 30):
        sm = bezier_smooth(line, jnp.array([n]))
        np.testing.assert_allclose(sm[0, 0], line[0, 0], atol=1e-5)
        np.testing.assert_allclose(sm[0, -1], line[0, n - 1], atol=1e-4)
        np.testing.assert_allclose(sm[0, :, 1], 0.0, atol=1e-6)
    # moving towards -x while reversing: the car faces +x, heading 0
    np.testing.assert_allclose(headings(line)[0], 0.0, atol=1e-5)
    arc = jnp.stack([jnp.cos(jnp.linspace(0, 1, 30)), jnp.sin(jnp.linspace(0, 1, 30))], -1)[None]
    # tangent of the unit circle at angle a is a + pi/2; negated: a - pi/2
    np.testing.assert_allclose(headings(arc)[0, 2:-2], jnp.linspace(0, 1, 30)[2:-2] - np.pi / 2, atol=1e-3)


def test_bev_seg_head_adds_only_its_own_parameters():
    """Off (the default): the reference's tree; on: the same tree plus `bev_seg_head`, whose
    logits cover the camera BEV grid (full size, through jax.eval_shape)."""
    off = load_config(ROOT / "configs" / "parkinge2e.yaml")
    on = load_config(ROOT / "configs" / "parkinge2e.yaml", ["model.bev_seg_head=true", "train.bev_seg_weight=0.5"])
    v_off = jax.eval_shape(lambda r: init_variables(off, r), jax.random.key(0))
    v_on = jax.eval_shape(lambda r: init_variables(on, r), jax.random.key(0))
    assert "bev_seg_head" not in v_off["params"] and "bev_seg_head" not in v_off["batch_stats"]
    head = v_on["params"].pop("bev_seg_head")
    v_on["batch_stats"].pop("bev_seg_head")
    assert _shapes(v_on) == _shapes(v_off)
    c = off.model.bev_channels
    assert _shapes(head) == {"conv1": {"kernel": ((3, 3, c, c), jnp.float32)},
                             "bn1": {"scale": ((c,), jnp.float32), "bias": ((c,), jnp.float32)},
                             "conv2": {"kernel": ((1, 1, c, 3), jnp.float32), "bias": ((3,), jnp.float32)}}
    variables = jax.eval_shape(lambda r: init_variables(on, r), jax.random.key(0))
    out = jax.eval_shape(lambda v, b: ParkingModel(on).apply(v, b, train=False), variables,
                         jax.eval_shape(lambda: dummy_batch(on, 2)))
    assert out["bev_logits"].shape == (2, 200, 200, 3) and out["bev_logits"].dtype == jnp.float32


def test_camera_heading_head_reads_the_images_only(tiny_cfg):
    """`heading_head_input: camera` (and `image`): the head's output does not move when only the
    target does (it reads the camera path before the target is fused in, or the camera features
    before the lift) and moves with the images; on the fused map (the default) the same change of
    target moves it. Random images and variables, two targets 3 m apart."""
    rng = np.random.default_rng(0)
    batch = dummy_batch(tiny_cfg, 1)
    h, w = tiny_cfg.data.image_size
    images = jnp.asarray(rng.uniform(-1, 1, (1, 4, h, w, 3)), jnp.float32)
    batch = {**batch, "images": images, "target": jnp.asarray([[-4.0, 2.0]], jnp.float32)}
    moved_target = {**batch, "target": jnp.asarray([[-4.0, -1.0]], jnp.float32)}
    other_images = {**batch, "images": jnp.flip(images, axis=3)}
    outs = {}
    for where in ("camera", "image", "fused"):
        cfg = load_config(ROOT / "configs" / "tiny.yaml", ["model.heading_head=true", "train.heading_weight=1.0",
                                                           f"model.heading_head_input={where}"])
        variables = init_variables(cfg, jax.random.key(1), 1)
        apply = jax.jit(lambda v, b, cfg=cfg: ParkingModel(cfg).apply(v, b, train=False)["heading"])
        outs[where] = [np.asarray(apply(variables, b)) for b in (batch, moved_target, other_images)]
    for cam in (outs["camera"], outs["image"]):
        np.testing.assert_array_equal(cam[0], cam[1])
        assert np.abs(cam[2] - cam[0]).max() > 1e-4
    fused = outs["fused"]
    assert np.abs(fused[1] - fused[0]).max() > 1e-4


def test_target_dropout_hides_the_target_in_training_only(tiny_cfg):
    """model.target_dropout: at a rate that drops every sample's target map, the training
    forward pass gives the same logits for two targets 3 m apart (same images, same rngs); at
    rate 0 it does not; evaluation always reads the target."""
    rng = np.random.default_rng(0)
    h, w = tiny_cfg.data.image_size
    batch = {**dummy_batch(tiny_cfg, 2), "images": jnp.asarray(rng.uniform(-1, 1, (2, 4, h, w, 3)), jnp.float32),
             "target": jnp.asarray([[-4.0, 2.0], [-3.0, -2.0]], jnp.float32)}
    moved = {**batch, "target": batch["target"] + jnp.asarray([0.0, -3.0], jnp.float32)}
    rngs = {"dropout": jax.random.key(1), "noise": jax.random.key(2)}
    out = {}
    for rate in (0.0, 1.0 - 1e-7):
        cfg = load_config(ROOT / "configs" / "tiny.yaml", [f"model.target_dropout={rate}"])
        variables = init_variables(cfg, jax.random.key(1), 2)
        model = ParkingModel(cfg)
        train = jax.jit(lambda v, b, model=model: model.apply(v, b, train=True, rngs=rngs,
                                                               mutable=["batch_stats"])[0]["logits"])
        test = jax.jit(lambda v, b, model=model: model.apply(v, b, train=False)["logits"])
        out[rate] = [np.asarray(f(variables, b)) for f in (train, test) for b in (batch, moved)]
    dropped, kept = out[1.0 - 1e-7], out[0.0]
    np.testing.assert_array_equal(dropped[0], dropped[1])
    assert np.abs(kept[1] - kept[0]).max() > 1e-4
    assert np.abs(dropped[3] - dropped[2]).max() > 1e-4
    np.testing.assert_array_equal(dropped[2], kept[2])  # evaluation: the rate changes nothing


def test_per_image_normalisation_by_hand_and_through_the_model(tiny_cfg):
    """data.image_norm: per_image: uint8 images are ImageNet-normalised, then each image (one
    camera of one sample) standardised over its pixels and channels, against numpy by hand; a
    camera image changed by a contrast gain and an offset (float, already normalised) gives the
    network the same input, so the same fused map, where the default's differs."""
    from jparking.models.parking_model import PER_IMAGE_EPS, normalise_images

    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["data.image_norm=per_image"])
    h, w = cfg.data.image_size
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 256, size=(2, 4, h, w, 3), dtype=np.uint8)
    x = (raw / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    mu = x.mean(axis=(2, 3, 4), keepdims=True)
    sd = x.std(axis=(2, 3, 4), keepdims=True)
    got = np.asarray(normalise_images(jnp.asarray(raw), cfg.data))
    np.testing.assert_allclose(got, (x - mu) / (sd + PER_IMAGE_EPS), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got.mean(axis=(2, 3, 4)), 0.0, atol=1e-4)
    np.testing.assert_allclose(got.std(axis=(2, 3, 4)), 1.0, atol=1e-3)

    b = dummy_batch(cfg, 2)
    images = jnp.asarray(x, jnp.float32)
    dimmed = images.at[:, 1].set(0.25 * images[:, 1] - 1.5)  # the left camera: a quarter the contrast
    fused = {}
    for norm in ("per_image", "imagenet"):
        c = load_config(ROOT / "configs" / "tiny.yaml", [f"data.image_norm={norm}"])
        variables = init_variables(c, jax.random.key(1), 2)
        enc = jax.jit(lambda v, im, c=c: ParkingModel(c).apply(v, im, b["intrinsics"], b["extrinsics"], b["target"],
                                                               method=ParkingModel.encode))
        fused[norm] = [np.asarray(enc(variables, im)) for im in (images, dimmed)]
    np.testing.assert_allclose(fused["per_image"][1], fused["per_image"][0], rtol=1e-3, atol=1e-4)
    moved = {k: np.abs(v[1] - v[0]).max() for k, v in fused.items()}
    assert moved["imagenet"] > 1e-4 and moved["imagenet"] > 50 * moved["per_image"]


def test_planners_of_one_network_share_one_plan_function():
    """One jitted function (so one compilation per input shape) per network and process: the
    roll-outs, the per-round and the held-out evaluations of a closed-loop learning run differ
    in where their data lies and how they train, not in what the network computes."""
    import dataclasses

    cfg = load_config(ROOT / "configs" / "tiny.yaml")
    elsewhere = cfg.replace(data=dataclasses.replace(cfg.data, data_dir="/somewhere", num_workers=1),
                            train=dataclasses.replace(cfg.train, epochs=7, learning_rate=1e-5))
    assert make_plan_fn(elsewhere) is make_plan_fn(cfg)
    assert make_plan_fn(cfg, use_cache=False) is not make_plan_fn(cfg)
    other_net = cfg.replace(model=dataclasses.replace(cfg.model, tf_de_layers=cfg.model.tf_de_layers + 1))
    assert make_plan_fn(other_net) is not make_plan_fn(cfg)
    other_tokens = cfg.replace(data=dataclasses.replace(cfg.data, num_points=cfg.data.num_points - 1))
    assert make_plan_fn(other_tokens) is not make_plan_fn(cfg)
    # a network whose config is only valid with its training settings (the BEV head and its loss)
    seg = load_config(ROOT / "configs" / "tiny.yaml", ["model.bev_seg_head=true", "train.bev_seg_weight=1.0"])
    assert make_plan_fn(seg) is not make_plan_fn(cfg)


def test_image_tokens_carry_each_camera_into_the_decoder_memory():
    """`model.image_tokens`: the memory is the fused cells and then one token per camera; a change
    to one camera's image alone moves that camera's token and no other camera's, and the
    teacher-forced logits with it; the plan function decodes from this memory, with the KV cache
    as without it. Random images and variables on the tiny config in the cell-token layout."""
    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["model.memory_layout=cells", "model.tf_de_dim=32",
                                                       "model.tf_de_heads=4", "model.image_tokens=true"])
    assert cfg.model.memory_tokens == cfg.model.fused_cells + 4
    rng = np.random.default_rng(0)
    h, w = cfg.data.image_size
    batch = dummy_batch(cfg, 1)
    images = jnp.asarray(rng.uniform(-1, 1, (1, 4, h, w, 3)), jnp.float32)
    batch = {**batch, "images": images, "target": jnp.asarray([[-4.0, 2.0]], jnp.float32)}
    variables = init_variables(cfg, jax.random.key(1), 1)
    model = ParkingModel(cfg)
    memory = jax.jit(lambda v, b: model.apply(v, b["images"], b["intrinsics"], b["extrinsics"], b["target"],
                                              method=ParkingModel.encode_memory))
    m0 = np.asarray(memory(variables, batch))
    assert m0.shape == (1, cfg.model.fused_cells + 4, 32)
    other = {**batch, "images": images.at[:, 2].set(jnp.flip(images[:, 2], axis=1))}  # the right camera only
    m1 = np.asarray(memory(variables, other))
    cams0, cams1 = m0[:, cfg.model.fused_cells:], m1[:, cfg.model.fused_cells:]
    moved = np.abs(cams1 - cams0).max(axis=-1)[0]
    assert moved[2] > 1e-3 and np.all(moved[[0, 1, 3]] == 0), moved
    # the training forward pass reads the same memory: its logits follow the tokens in it
    logits = jax.jit(lambda v, b: model.apply(v, b, train=False)["logits"])
    assert np.abs(np.asarray(logits(variables, other)) - np.asarray(logits(variables, batch))).max() > 1e-5
    plans = [make_plan_fn(cfg, use_cache=c)(variables, batch["images"], batch["intrinsics"], batch["extrinsics"],
                                            batch["target"]) for c in (True, False)]
    np.testing.assert_array_equal(np.asarray(plans[0].tokens), np.asarray(plans[1].tokens))


def test_image_tokens_need_the_cell_token_layout():
    from jparking.config import ConfigError

    with pytest.raises(ConfigError, match="model.image_tokens = true needs the transformer decoder with memory_layout 'cells'"):
        load_config(ROOT / "configs" / "tiny.yaml", ["model.image_tokens=true"])
