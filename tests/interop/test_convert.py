"""The converter: names and shapes against the reference, round trips, errors, files and runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.interop.interop_common import REFERENCE_DIR, ROOT, VARIANTS, jparking_config
from jparking.interop.convert import (PREFIX, ConversionError, _bn_modules, from_reference, load_backbone_weights,
                                      reference_layout, to_torch_state_dict, torch_module_path)

SHAPES = ("b4", "b0", "b4_depth", "b4_gru")


def reference_shapes(name: str) -> dict[str, list[int]]:
    return json.loads((REFERENCE_DIR / f"parkinge2e_{name}.shapes.json").read_text())["state_dict"]


def test_module_path_rule():
    assert torch_module_path(("lss_bev_model", "cam_encoder", "feature_layer_1_0", "convs_4_1")) == \
        ["lss_bev_model", "cam_encoder", "feature_layer_1", "0", "convs", "4", "1"]
    assert torch_module_path(("feature_layer_2", "conv_3")) == ["feature_layer_2", "conv", "3"]
    assert torch_module_path(("backbone", "_blocks_12", "_bn0")) == ["backbone", "_blocks", "12", "_bn0"]
    assert torch_module_path(("image_res_encoder", "layer2_0", "downsample_1")) == \
        ["image_res_encoder", "layer2", "0", "downsample", "1"]


@pytest.mark.parametrize("name", SHAPES)
def test_layout_names_every_reference_tensor(name):
    """Every jparking leaf maps to a reference key of the right shape, and the used reference
    keys are exactly those (the rest: buffers, num_batches_tracked, layer4)."""
    cfg = jparking_config(name)
    leaves = reference_layout(cfg)
    ref = reference_shapes(name)
    ours = {leaf.key: list(leaf.torch_shape) for leaf in leaves}
    assert all(ref.get(k) == s for k, s in ours.items()), [k for k, s in ours.items() if ref.get(k) != s][:10]
    rest = {k for k in ref if k not in ours}
    bn = _bn_modules(leaves)
    odd = [k for k in rest if not (k.rsplit(".", 1)[-1] in ("frustum", "bev_res", "bev_start_pos", "bev_dim")
                                   or ".layer4." in k
                                   or (k.endswith(".num_batches_tracked") and k.rsplit(".", 1)[0] in bn))]
    assert not odd, odd


def test_oracle_state_dict_is_the_reference_layout():
    """The parity oracle has exactly the reference's keys, in order, with its shapes and totals."""
    pytest.importorskip("torch")
    pytest.importorskip("efficientnet_pytorch")
    from tests.interop.torch_reference import ParkingModel, RefConfig

    for name in SHAPES:
        model = ParkingModel(RefConfig(**VARIANTS[name][0]))
        ref = json.loads((REFERENCE_DIR / f"parkinge2e_{name}.shapes.json").read_text())
        got = {k: list(v.shape) for k, v in model.state_dict().items()}
        assert list(got) == list(ref["state_dict"]) and got == ref["state_dict"], name
        assert sum(p.numel() for p in model.parameters()) == ref["parameters_total"], name


def test_round_trip_reference_to_jparking_and_back(b0_oracle_sd, b0_cfg):
    variables, report = from_reference(b0_oracle_sd, b0_cfg)
    assert report.converted == len({leaf.key for leaf in reference_layout(b0_cfg)})
    back = to_torch_state_dict(variables, b0_cfg)
    assert list(back) == list(b0_oracle_sd) or set(back) == set(b0_oracle_sd)
    for key, want in b0_oracle_sd.items():
        if key.endswith("num_batches_tracked") or ".layer4." in key:
            continue  # not kept (layer4 comes back as zeros)
        np.testing.assert_array_equal(back[key], want.numpy(), err_msg=key)
    # and the Lightning prefix is accepted
    prefixed = {PREFIX + k: v for k, v in b0_oracle_sd.items()}
    prefixed["loss_func.dummy"] = b0_oracle_sd["lss_bev_model.bev_res"]  # other Lightning modules are ignored
    again, _ = from_reference(prefixed, b0_cfg)
    np.testing.assert_array_equal(again["params"]["bev_query"]["pos_embed"], variables["params"]["bev_query"]["pos_embed"])


def test_qkv_split_order(b0_oracle_sd, b0_cfg):
    variables, _ = from_reference(b0_oracle_sd, b0_cfg)
    w = b0_oracle_sd["trajectory_decoder.tf_decoder.layers.1.multihead_attn.in_proj_weight"].numpy()
    b = b0_oracle_sd["trajectory_decoder.tf_decoder.layers.1.multihead_attn.in_proj_bias"].numpy()
    attn = variables["params"]["trajectory_decoder"]["tf_decoder"]["layers_1"]["multihead_attn"]
    for i, name in enumerate(("q_proj", "k_proj", "v_proj")):
        np.testing.assert_array_equal(attn[name]["kernel"], w[256 * i:256 * (i + 1)].T)
        np.testing.assert_array_equal(attn[name]["bias"], b[256 * i:256 * (i + 1)])


def _error(sd, cfg) -> str:
    with pytest.raises(ConversionError) as e:
        from_reference(sd, cfg)
    return str(e.value)


def test_mismatched_frustum_names_the_config_field(b0_oracle_sd, b0_cfg):
    # the checkpoint was made for 64×64 images; the config says 128×128
    cfg = jparking_config("b0", (128, 128))
    msg = _error(b0_oracle_sd, cfg)
    assert "data.image_size" in msg and "frustum" in msg
    sd = dict(b0_oracle_sd)
    sd["lss_bev_model.frustum"] = sd["lss_bev_model.frustum"][:40]  # other depth bins
    assert "model.d_bound" in _error(sd, b0_cfg)


@pytest.mark.parametrize("buffer,value,field", [
    ("bev_res", [0.2, 0.1, 20.0], "model.bev_x_bound"),
    ("bev_start_pos", [-9.95, -4.95, 0.0], "model.bev_y_bound"),
    ("bev_dim", [200, 200, 2], "model.bev_z_bound"),
])
def test_mismatched_bev_grid_names_the_config_field(b0_oracle_sd, b0_cfg, buffer, value, field):
    import torch

    sd = dict(b0_oracle_sd)
    sd[f"lss_bev_model.{buffer}"] = torch.tensor(value, dtype=sd[f"lss_bev_model.{buffer}"].dtype)
    msg = _error(sd, b0_cfg)
    assert field in msg and buffer in msg, msg


def test_missing_unexpected_and_misshaped_keys_are_listed(b0_oracle_sd, b0_cfg):
    import torch

    sd = dict(b0_oracle_sd)
    del sd["trajectory_decoder.output.bias"]
    del sd["lss_bev_model.cam_encoder.backbone._blocks.3._bn1.running_var"]
    sd["bev_query.extra.weight"] = torch.zeros(3)
    sd["image_res_encoder.conv1.weight"] = torch.zeros(64, 32, 7, 7)
    msg = _error(sd, b0_cfg)
    assert "2 missing" in msg and "trajectory_decoder.output.bias" in msg
    assert "lss_bev_model.cam_encoder.backbone._blocks.3._bn1.running_var" in msg
    assert "1 unexpected" in msg and "bev_query.extra.weight" in msg
    assert "1 mis-shaped" in msg and "image_res_encoder.conv1.weight [64, 32, 7, 7] (expected [64, 64, 7, 7])" in msg


def test_missing_buffer_is_an_error(b0_oracle_sd, b0_cfg):
    sd = dict(b0_oracle_sd)
    del sd["lss_bev_model.bev_dim"]
    assert "lss_bev_model.bev_dim" in _error(sd, b0_cfg)


def test_other_variant_gets_a_hint(b0_oracle_sd):
    msg = _error(b0_oracle_sd, jparking_config("b4", (64, 64)))
    assert "--set model.backbone=efficientnet-b0" in msg


def test_plus_fusion_skips_bev_query(b0_oracle_sd):
    from jparking.config import load_config

    cfg = load_config(ROOT / "configs" / "parkinge2e.yaml", ["model.backbone=efficientnet-b0",
                                                             "model.fusion_method=plus", "data.image_size=[64,64]"])
    variables, report = from_reference(b0_oracle_sd, cfg)
    assert "bev_query" not in variables["params"]
    assert any("bev_query" in r for r in report.skipped)


def test_scaled_backbone_is_refused(b0_oracle_sd):
    from jparking.config import load_config

    cfg = load_config("configs/tiny.yaml")
    with pytest.raises(ConversionError, match="backbone_width_scale"):
        from_reference(b0_oracle_sd, cfg)


# ---------------------------------------------------------------------------------------------- files


def test_cli_lightning_checkpoint_to_run_and_back(tmp_path, b0_oracle_sd, b0_cfg):
    """convert → a run directory that load_for_inference reads; --to-torch writes it back."""
    import torch

    from jparking.config import save_config
    from jparking.interop.convert import main, read_state_dict
    from jparking.train.checkpoint import load_for_inference

    ckpt = tmp_path / "ref.ckpt"
    torch.save({"epoch": 3, "state_dict": {PREFIX + k: v for k, v in b0_oracle_sd.items()}}, ckpt)
    save_config(b0_cfg, tmp_path / "b0.yaml")
    out = tmp_path / "run"
    assert main(["--torch-ckpt", str(ckpt), "--config", str(tmp_path / "b0.yaml"), "--out", str(out)]) == 0
    cfg, variables = load_for_inference(out, "latest")
    assert cfg == b0_cfg
    want, _ = from_reference(b0_oracle_sd, b0_cfg)
    np.testing.assert_array_equal(np.asarray(variables["batch_stats"]["image_res_encoder"]["bn1"]["var"]),
                                  want["batch_stats"]["image_res_encoder"]["bn1"]["var"])
    # a second conversion into the same directory is refused
    assert main(["--torch-ckpt", str(ckpt), "--config", str(tmp_path / "b0.yaml"), "--out", str(out)]) == 2
    # back to a reference .ckpt
    assert main(["--to-torch", "--workdir", str(out), "--checkpoint", "latest", "--out", str(tmp_path / "back.ckpt")]) == 0
    back = read_state_dict(tmp_path / "back.ckpt")
    assert set(back) == {PREFIX + k for k in b0_oracle_sd}
    key = "trajectory_decoder.tf_decoder.layers.0.self_attn.in_proj_weight"
    np.testing.assert_array_equal(back[PREFIX + key].numpy(), b0_oracle_sd[key].numpy())
    # a strict load into the oracle accepts it
    from tests.interop.interop_common import oracle
    oracle("b0", (64, 64), seed=5).load_state_dict({k[len(PREFIX):]: v for k, v in back.items()}, strict=True)


def test_cli_errors(tmp_path, capsys):
    pytest.importorskip("torch")
    from jparking.interop.convert import main

    assert main(["--torch-ckpt", str(tmp_path / "nope.ckpt"), "--out", str(tmp_path / "o")]) == 2
    assert "no such checkpoint file" in capsys.readouterr().err
    (tmp_path / "junk.ckpt").write_bytes(b"not a pickle")
    assert main(["--torch-ckpt", str(tmp_path / "junk.ckpt"), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable PyTorch checkpoint (UnpicklingError: invalid load key" in capsys.readouterr().err


# A module standing in for the reference's utils/config.py, written into a temporary folder so
# that a checkpoint can pickle an instance of its class; the folder is gone before loading.
_CONFIG_MODULE = """
import dataclasses
import torch


@dataclasses.dataclass
class Configuration:
    data_dir: str
    training_dir: str
    validation_dir: str
    batch_size: int
    backbone: str
    process_dim: list
    xy_max: float
    bev_x_bound: list
    tf_de_dropout: float
    add_noise_to_target: bool
    device: torch.device = torch.device("cpu")
    resume_path: str = None
    use_depth_distribution: bool = False
"""


def _lightning_checkpoint(path, tmp_path, state_dict, **cfg_fields):
    """torch.save a checkpoint as the reference's Lightning training writes it, its
    hyper-parameters an instance of `utils.config.Configuration`; afterwards no module
    `utils.config` can be imported."""
    import importlib
    import importlib.util
    import sys
    import types

    import torch

    src = tmp_path / "reference_src"
    (src / "utils").mkdir(parents=True)
    (src / "utils" / "config.py").write_text(_CONFIG_MODULE)
    # loaded from its file under the reference's module name, where pickle looks the class up
    spec = importlib.util.spec_from_file_location("utils.config", src / "utils" / "config.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["utils"], sys.modules["utils.config"] = types.ModuleType("utils"), module
    sys.modules["utils"].config = module
    try:
        spec.loader.exec_module(module)
        configuration = module.Configuration
        params = list(state_dict.values())[:2]
        torch.save({
            "epoch": 39, "global_step": 31200, "pytorch-lightning_version": "1.9.5",
            "state_dict": state_dict,
            "loops": {"fit_loop": {"state_dict": {}, "epoch_progress": {"current": {"completed": 39}}}},
            "callbacks": {"ModelCheckpoint{'monitor': 'val_loss', 'mode': 'min'}": {
                "monitor": "val_loss", "best_model_score": torch.tensor(0.25), "dirpath": "./ckpt/exp_1"}},
            "optimizer_states": [{"state": {i: {"step": torch.tensor(31200.0), "exp_avg": torch.zeros_like(p),
                                                "exp_avg_sq": torch.zeros_like(p)} for i, p in enumerate(params)},
                                  "param_groups": [{"lr": 1e-4, "betas": (0.9, 0.999), "weight_decay": 1e-5,
                                                    "params": list(range(len(params)))}]}],
            "lr_schedulers": [{"T_max": 40, "eta_min": 0, "base_lrs": [1e-4], "last_epoch": 39,
                               "_last_lr": [1.5e-7]}],
            "hparams_name": "cfg",
            "hyper_parameters": {"cfg": configuration(**cfg_fields)},
        }, str(path))
    finally:
        for name in ("utils.config", "utils"):
            sys.modules.pop(name, None)
    with pytest.raises(ImportError):
        importlib.import_module("utils.config")


def test_reads_a_checkpoint_of_the_reference_training(tmp_path, b0_oracle_sd, b0_cfg):
    """A Lightning checkpoint whose hyper-parameters are an instance of a class that cannot be
    imported: the weights convert, the hyper-parameters come back as plain data, and where
    they disagree with the config the difference is named."""
    import sys

    from jparking.interop.convert import hyper_parameter_differences, read_checkpoint

    ckpt = tmp_path / "epoch=39.ckpt"
    sd = {PREFIX + k: v for k, v in b0_oracle_sd.items()}
    fields = dict(data_dir="./e2e_dataset/", training_dir="train", validation_dir="val", batch_size=1,
                  backbone="efficientnet-b0", process_dim=[64, 64], xy_max=12, bev_x_bound=[-10.0, 10.0, 0.1],
                  tf_de_dropout=b0_cfg.model.tf_de_dropout, add_noise_to_target=True)
    _lightning_checkpoint(ckpt, tmp_path, sd, **fields)
    got = read_checkpoint(ckpt)
    assert "utils" not in sys.modules
    assert set(got.state_dict) == set(sd)
    key = PREFIX + "trajectory_decoder.tf_decoder.layers.0.self_attn.in_proj_weight"
    np.testing.assert_array_equal(got.state_dict[key].numpy(), sd[key].numpy())
    assert got.hyper_parameters == {"cfg": {**fields, "device": "cpu", "resume_path": None,
                                            "use_depth_distribution": False}}
    assert got.meta == {"epoch": 39, "global_step": 31200, "pytorch-lightning_version": "1.9.5", "hparams_name": "cfg"}
    assert hyper_parameter_differences(got.hyper_parameters, b0_cfg) == []
    variables, _ = from_reference(got.state_dict, b0_cfg)
    want, _ = from_reference(b0_oracle_sd, b0_cfg)
    np.testing.assert_array_equal(variables["params"]["image_res_encoder"]["conv1"]["kernel"],
                                  want["params"]["image_res_encoder"]["conv1"]["kernel"])
    # the same checkpoint, trained at another xy_max and input size: both named
    other = tmp_path / "other.ckpt"
    _lightning_checkpoint(other, tmp_path / "o", sd, **{**fields, "xy_max": 10.0, "process_dim": [128, 64]})
    assert hyper_parameter_differences(read_checkpoint(other).hyper_parameters, b0_cfg) == [
        "process_dim = [128, 64] in the checkpoint, data.image_size = [64, 64] in the config "
        "(process_dim is [width, height])",
        "xy_max = 10.0 in the checkpoint, data.xy_max = 12.0 in the config"]


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("zip_format", [True, False])
def test_a_checkpoint_that_would_run_a_command_is_refused(tmp_path, capsys, zip_format):
    torch = pytest.importorskip("torch")
    from jparking.interop.convert import CheckpointRefused, main, read_checkpoint

    marker = tmp_path / "ran"
    ckpt = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(3)}, "hyper_parameters": {"cfg": _RunsACommand(marker)}},
               str(ckpt), _use_new_zipfile_serialization=zip_format)
    with pytest.raises(CheckpointRefused, match=r"evil.ckpt: the file calls posix.system\('touch .*ran'\)"):
        read_checkpoint(ckpt)
    assert main(["--torch-ckpt", str(ckpt), "--out", str(tmp_path / "o")]) == 2
    assert "nothing was run" in capsys.readouterr().err
    assert not marker.exists()


# ---------------------------------------------------------------------------------------------- backbone


def test_efficientnet_imagenet_weights_into_the_backbone(tmp_path, b0_cfg):
    """An efficientnet_pytorch state dict file (as its released ImageNet weights) fills the backbone;
    the blocks past the truncation and the classifier head are skipped."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("efficientnet_pytorch")
    import jax
    from efficientnet_pytorch import EfficientNet

    from jparking.models import init_variables

    net = EfficientNet.from_name("efficientnet-b0")
    torch.save(net.state_dict(), tmp_path / "efficientnet-b0.pth")
    base = init_variables(b0_cfg, jax.random.PRNGKey(0))
    loaded, report = load_backbone_weights(base, tmp_path / "efficientnet-b0.pth", b0_cfg)
    bb = loaded["params"]["lss_bev_model"]["cam_encoder"]["backbone"]
    np.testing.assert_array_equal(bb["_blocks_4"]["_depthwise_conv"]["kernel"],
                                  net._blocks[4]._depthwise_conv.weight.detach().numpy().transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(loaded["batch_stats"]["lss_bev_model"]["cam_encoder"]["backbone"]["_bn0"]["var"],
                                  net._bn0.running_var.numpy())
    # everything else is untouched
    np.testing.assert_array_equal(loaded["params"]["bev_query"]["pos_embed"], base["params"]["bev_query"]["pos_embed"])
    assert any("past block 10" in r for r in report.skipped) and any("classifier" in r for r in report.skipped)
    # B4 weights for a B0 config: an error that names the backbone
    with pytest.raises(ConversionError, match="model.backbone = efficientnet-b0"):
        load_backbone_weights(base, EfficientNet.from_name("efficientnet-b4").state_dict(), b0_cfg)


@pytest.mark.slow
def test_train_py_resumes_a_converted_run(tmp_path, small_dataset):
    """A run written by the converter (here from fresh variables, as --backbone-weights does) is
    resumed by train.py at step 0: fine-tuning a reference checkpoint or a pretrained backbone."""
    import subprocess
    import sys

    import jax

    from jparking.config import load_config
    from jparking.interop.convert import write_run
    from jparking.models import init_variables
    from jparking.train.checkpoint import load_for_inference

    sets = ["data.num_workers=0", "train.val_greedy_samples=4", "train.log_every_steps=1",
            "train.schedule=constant", "train.learning_rate=3e-3"]
    cfg = load_config(ROOT / "configs" / "tiny.yaml", sets)
    variables = init_variables(cfg, jax.random.PRNGKey(7))
    run = write_run(tmp_path / "run", cfg, variables)
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "tiny.yaml"), "--workdir",
           str(run), "--data", str(small_dataset), "--max-steps", "1"]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed from" in r.stderr and "at step 0" in r.stderr
    _, after = load_for_inference(run, "latest")
    before = np.asarray(variables["params"]["trajectory_decoder"]["output"]["kernel"])
    moved = np.abs(np.asarray(after["params"]["trajectory_decoder"]["output"]["kernel"]) - before).max()
    assert 0 < moved < 0.1  # one Adam step of lr 3e-3 from the converted weights
