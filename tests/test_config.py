"""Config loading: our YAML files, the reference's flat file, and clear errors."""

import dataclasses

import pytest
import yaml

from jparking.config import Config, ConfigError, load_config, save_config


def test_shipped_configs_load():
    for name in ("parkinge2e", "tiny"):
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


@pytest.mark.parametrize("text,match", [
    ("train: {batchsize: 4}", r"train: unknown key\(s\) \['batchsize'\]"),
    ("train: {batch_size: four}", r"train.batch_size = 'four': expected an integer"),
    ("data: {traj_downsample_stride: -3}", r"data.traj_downsample_stride = -3: expected a positive"),
    ("data: {read_threads: 0}", r"data.read_threads = 0: expected a positive"),
    ("model: {bev_x_bound: [-10.0, 10.0, 0.3]}", r"model.bev_x_bound = .*divisible by its step"),
    ("data: {image_size: [250, 256]}", r"data.image_size = \[250, 256\]: expected both sides divisible by the backbone stride 16"),
    ("model: {fusion_method: sum}", r"model.fusion_method = 'sum': expected one of \['query', 'plus', 'concat'\]"),
    ("model: {use_depth_distribution: 1}", r"expected true or false"),
    ("sim: {scenes: [A, D]}", r"sim.scenes = .*subset of A, B, C"),
    ("sim: {recovery_fraction: 1.5}", r"sim.recovery_fraction = 1.5: expected a fraction in \[0, 1\]"),
    ("modle: {}", r"unknown section"),
])
def test_bad_values_name_key(tmp_path, text, match):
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
