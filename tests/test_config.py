"""Config loading: our YAML files, the reference's flat file, and clear errors."""

import dataclasses

import pytest
import yaml

from jparking.config import Config, ConfigError, load_config, save_config


def test_shipped_configs_load():
    for name in ("parkinge2e", "tiny", "quickstart", "long"):
        cfg = load_config(f"configs/{name}.yaml")
        assert isinstance(cfg, Config)
    ref = load_config("configs/parkinge2e.yaml")
    assert ref.model.backbone == "efficientnet-b4" and ref.model.bev_shape == (200, 200, 1)
    assert ref.model.depth_bins == 48 and ref.data.seq_len == 63 and ref.data.vocab_size == 1203
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.train.epochs = 3


def test_reference_flat_yaml(tmp_path):
    flat = {"data_dir": "./e2e_parking/", "epochs": 40, "learning_rate": 0.0001, "weight_decay": 0.00001,
            "batch_size": 1, "num_workers": 8, "training_map": "Town04_Opt", "token_nums": 1200,
            "autoregressive_points": 30, "item_number": 2, "traj_downsample_stride": 3,
            "add_noise_to_target": True, "target_noise_threshold": 0.5, "target_range": 1.4,
            "bev_encoder_in_channel": 64, "bev_x_bound": [-10.0, 10.0, 0.1], "d_bound": [0.5, 12.5, 0.25],
            "backbone": "efficientnet-b4", "tf_de_dim": 256, "use_depth_distribution": False,
            "fusion_method": "query", "decoder_method": "transformer", "process_dim": [256, 256]}
    p = tmp_path / "training_real.yaml"
    p.write_text(yaml.safe_dump(flat))
    cfg = load_config(p)
    assert cfg.train.batch_size == 1 and cfg.data.num_workers == 8 and cfg.data.data_dir == "./e2e_parking/"
    assert cfg.model.bev_channels == 64 and cfg.train.learning_rate == 1e-4
    flat["no_such_key"] = 3
    p.write_text(yaml.safe_dump(flat))
    with pytest.raises(ConfigError, match="unknown reference key 'no_such_key'"):
        load_config(p)


# The reference's shipped config/training_real.yaml: every key it holds, with its values.
PARKINGE2E_TRAINING_REAL = """
data_dir: './e2e_dataset/'
training_dir: "train"
validation_dir: "val"
data_mode: "real_scene"
num_gpus: 1
cuda_device_index: "0"
log_root_dir: './log/'
checkpoint_root_dir: './ckpt'
log_every_n_steps: 10
check_val_every_n_epoch: 5
epochs: 40
learning_rate: 0.0001
weight_decay: 0.00001
batch_size: 1
num_workers: 8
# resume_path: ""
autoregressive_points: 30
traj_downsample_stride: 3
item_number: 2
token_nums: 1200
append_token: 3
xy_max: 12
process_dim: [256, 256]
bev_encoder_in_channel: 64
bev_x_bound: [-10.0, 10.0, 0.1]
bev_y_bound: [-10.0, 10.0, 0.1]
bev_z_bound: [-10.0, 10.0, 20.0]
d_bound: [0.5, 12.5, 0.25]
final_dim: [256, 256]
bev_down_sample: 8
backbone: "efficientnet-b4"
add_noise_to_target: True
target_noise_threshold: 0.5
target_range: 1.4
use_fuzzy_target: False
fusion_method: "query"
query_en_dim: 256
query_en_heads: 4
query_en_layers: 4
query_en_dropout: 0.05
query_en_bev_length: 256
decoder_method: "transformer"
tf_de_dim: 256
tf_de_heads: 4
tf_de_layers: 4
tf_de_dropout: 0.05
"""


def test_parkinge2e_shipped_config(tmp_path, caplog):
    p = tmp_path / "training_real.yaml"
    p.write_text(PARKINGE2E_TRAINING_REAL)
    with caplog.at_level("WARNING", logger="jparking.config"):
        cfg = load_config(p)
    d, m, t = cfg.data, cfg.model, cfg.train
    assert (d.data_dir, d.train_split, d.val_split) == ("./e2e_dataset/", "train", "val")
    assert (d.num_points, d.traj_downsample_stride, d.item_number, d.token_nums, d.xy_max) == (30, 3, 2, 1200, 12.0)
    assert d.image_size == (256, 256) and d.num_workers == 8
    assert (t.epochs, t.learning_rate, t.weight_decay, t.batch_size) == (40, 1e-4, 1e-5, 1)
    assert (t.log_every_steps, t.val_every_epochs) == (10, 5)
    assert m.backbone == "efficientnet-b4" and m.bev_channels == 64 and m.bev_shape == (200, 200, 1)
    assert m.depth_bins == 48 and m.bev_down_sample == 8
    assert (m.add_noise_to_target, m.target_noise_threshold, m.target_range) == (True, 0.5, 1.4)
    assert (m.fusion_method, m.query_en_dim, m.query_en_heads, m.query_en_layers, m.query_en_dropout) == \
        ("query", 256, 4, 4, 0.05)
    assert (m.decoder_method, m.tf_de_dim, m.tf_de_heads, m.tf_de_layers, m.tf_de_dropout) == \
        ("transformer", 256, 4, 4, 0.05)
    warned = " ".join(r.getMessage() for r in caplog.records)
    for key in ("data_mode", "num_gpus", "cuda_device_index", "log_root_dir", "checkpoint_root_dir"):
        assert key in warned
    # the commented resume_path, set
    p.write_text(PARKINGE2E_TRAINING_REAL + 'resume_path: "ckpt/last.ckpt"\n')
    assert load_config(p).train == t


@pytest.mark.parametrize("change,match", [
    ({"process_dim": [256, 128], "final_dim": [256, 256]},
     r"final_dim = \[256, 256\]: expected the input size \[height, width\] = \[128, 256\]"),
    ({"query_en_bev_length": 100}, r"query_en_bev_length = 100: expected 256"),
    ({"use_fuzzy_target": True}, r"use_fuzzy_target = True: expected false"),
    ({"process_dim": [256]}, r"process_dim = \[256\]: expected two integers \[width, height\]"),
    ({"training_dir": "a/b"}, r"data.train_split = 'a/b': expected the name of a folder"),
    ({"validation_dir": "train"}, r"data.val_split = 'train': expected a folder other than train_split"),
])
def test_parkinge2e_config_inconsistent(tmp_path, change, match):
    flat = yaml.safe_load(PARKINGE2E_TRAINING_REAL)
    flat.update(change)
    p = tmp_path / "training_real.yaml"
    p.write_text(yaml.safe_dump(flat))
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_parkinge2e_process_dim_is_width_height(tmp_path):
    flat = yaml.safe_load(PARKINGE2E_TRAINING_REAL)
    flat.update(process_dim=[512, 256], final_dim=[256, 512])
    p = tmp_path / "training_real.yaml"
    p.write_text(yaml.safe_dump(flat))
    assert load_config(p).data.image_size == (256, 512)


@pytest.mark.parametrize("text,match", [
    ("train: {batchsize: 4}", r"train: unknown key\(s\) \['batchsize'\]"),
    ("train: {batch_size: four}", r"train.batch_size = 'four': expected an integer"),
    ("data: {traj_downsample_stride: -3}", r"data.traj_downsample_stride = -3: expected a positive"),
    ("data: {read_threads: 0}", r"data.read_threads = 0: expected a positive"),
    ("train: {barrier_timeout_s: 0}", r"train.barrier_timeout_s = 0: expected a positive"),
    ("model: {bev_x_bound: [-10.0, 10.0, 0.3]}", r"model.bev_x_bound = .*divisible by its step"),
    ("data: {image_size: [250, 256]}",
     r"data.image_size = \[250, 256\]: expected both sides divisible by the backbone stride 16"),
    ("model: {fusion_method: sum}", r"model.fusion_method = 'sum': expected one of \['query', 'plus', 'concat'\]"),
    ("model: {use_depth_distribution: 1}", r"expected true or false"),
    ("sim: {scenes: [A, D]}", r"sim.scenes = .*subset of A, B, C"),
    ("sim: {recovery_fraction: 1.5}", r"sim.recovery_fraction = 1.5: expected a fraction in \[0, 1\]"),
    ("sim: {yaw_change_deg: [120, 60]}", r"sim.yaw_change_deg = \(120.0, 60.0\): expected \(min, max\) degrees"),
    ("sim: {expert_clearance: [0.2, 0.4]}", r"sim.expert_clearance = \(0.2, 0.4\): expected .* largest first"),
    ("sim: {expert_clearance: [0.5, 0]}", r"sim.expert_clearance = \(0.5, 0.0\): expected clearances in metres in \(0, 2\]"),
    ("modle: {}", r"unknown section"),
    ("model: {bev_seg_head: true}", r"model.bev_seg_head = true with train.bev_seg_weight = 0.0: expected both on"),
    ("train: {bev_seg_weight: 0.5}", r"model.bev_seg_head = false with train.bev_seg_weight = 0.5"),
    ("model: {heading_head: true}", r"model.heading_head = true with train.heading_weight = 0.0: expected both on"),
    ("train: {heading_weight: -1}", r"train.heading_weight = -1.0: expected a non-negative"),
    ("train: {depth_weight: 1.0}", r"train.depth_weight = 1.0 with model.use_depth_distribution = false"),
    ("train: {depth_weight: -0.5}", r"train.depth_weight = -0.5: expected a non-negative"),
    ("train: {bev_seg_class_weights: [1, 0, 2]}", r"train.bev_seg_class_weights = \(1.0, 0.0, 2.0\): expected three positive"),
    ("sim: {write_bev_gt: 1}", r"sim.write_bev_gt = 1: expected true or false"),
    ("train: {token_label_sigma: -1}", r"train.token_label_sigma = -1.0: expected a non-negative"),
    ("train: {token_label_mix: 0}", r"train.token_label_mix = 0.0: expected a number in \(0, 1\]"),
    ("dagger: {oracle_lateral_m: -0.1}", r"dagger.oracle_lateral_m = -0.1: expected a non-negative"),
    ("dagger: {oracle_yaw_deg: 10}", r"dagger.oracle_yaw_deg = 10.0: expected less than eval.max_yaw_error_deg = 10.0"),
    # 0.35 m + 1.35 m · sin 12° = 0.63 m: the goal's footprint centre past the tolerance's 0.6 m
    ("{dagger: {oracle_lateral_m: 0.35, oracle_yaw_deg: 12}, eval: {max_yaw_error_deg: 15}}",
     r"dagger.oracle_lateral_m = 0.35 with oracle_yaw_deg = 12.0: the goal's footprint centre moves up to 0.63 m"),
    ("eval: {plan_directions: forward}", r"eval.plan_directions = 'forward': expected one of \['reverse', 'path'\]"),
    ("dagger: {oracle_pullout_m: -1}", r"dagger.oracle_pullout_m = -1.0: expected a non-negative"),
    ("dagger: {states_per_failed_episode: -2}", r"dagger.states_per_failed_episode = -2: expected a non-negative"),
    ("dagger: {interpolate: 0}", r"dagger.interpolate = 0.0: expected a fraction in \(0, 1\]"),
    ("train: {ema_decay: 1}", r"train.ema_decay = 1.0: expected a number in \[0, 1\)"),
    ("data: {image_norm: per_camera}", r"data.image_norm = 'per_camera': expected one of \['imagenet', 'per_image'\]"),
    ("dagger: {oracle_pullout_m: 2}",
     r"dagger.oracle_pullout_m = 2.0 with eval.plan_directions = 'reverse': expected eval.plan_directions = 'path'"),
])
def test_bad_values_name_key(tmp_path, text, match):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


@pytest.mark.parametrize("old,new", [("conv", "xla"), ("shifted", "cpu"), ("auto", "auto")])
def test_renamed_depthwise_impl_loads_as_kernels(tmp_path, caplog, old, new):
    p = tmp_path / "c.yaml"
    p.write_text(f"model: {{depthwise_impl: {old}}}")
    with caplog.at_level("WARNING", logger="jparking.config"):
        assert load_config(p).model.kernels == new
        assert load_config(None, [f"model.depthwise_impl={old}"]).model.kernels == new
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert f"model.depthwise_impl = {old} is deprecated: read as kernels = {new}" in warned


@pytest.mark.parametrize("text,match", [
    ("model: {depthwise_impl: grouped}",
     r"model.depthwise_impl = 'grouped': expected one of \['auto', 'conv', 'shifted'\] \(depthwise_impl is now "
     r"kernels: auto -> auto, conv -> xla, shifted -> cpu\)"),
    ("model: {depthwise_impl: conv, kernels: cpu}",
     r"model.depthwise_impl = 'conv' and kernels = 'cpu': expected kernels alone"),
    ("model: {kernels: gpu}", r"model.kernels = 'gpu': expected one of \['auto', 'xla', 'cpu'\]"),
])
def test_renamed_key_errors(tmp_path, text, match):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_overrides_and_round_trip(tmp_path):
    cfg = load_config("configs/tiny.yaml", ["train.batch_size=2", "model.dtype=bfloat16"])
    assert cfg.train.batch_size == 2 and cfg.model.dtype == "bfloat16"
    save_config(cfg, tmp_path / "resolved.yaml")
    assert load_config(tmp_path / "resolved.yaml") == cfg
    with pytest.raises(ConfigError, match="override 'batch_size=2'"):
        load_config(None, ["batch_size=2"])
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml")
