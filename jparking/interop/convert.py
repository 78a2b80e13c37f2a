"""PyTorch ParkingE2E checkpoints ↔ jparking variables (docs/interop.md).

    # a reference checkpoint (Lightning .ckpt as its training writes it, or a bare state dict)
    # -> a jparking run directory
    python -m jparking.interop.convert --torch-ckpt last.ckpt --config configs/parkinge2e.yaml --out runs/ref
    python evaluate.py --workdir runs/ref --checkpoint latest

    # a fresh run whose backbone starts from efficientnet_pytorch ImageNet weights; train.py resumes it
    python -m jparking.interop.convert --backbone-weights efficientnet-b4-6ed6700e.pth --out runs/b4
    python train.py --config configs/parkinge2e.yaml --workdir runs/b4 --data DATA

    # a jparking run -> a reference-format state dict (Lightning layout, `parking_model.` prefix)
    python -m jparking.interop.convert --to-torch --workdir runs/b4 --checkpoint best --out b4.ckpt

Names: every jparking leaf has exactly one reference key (a packed attention in-projection has
three leaves). The rule is the one of jparking/models/parking_model.py read backwards: a flax
module name `name_3_1` is the torch path `name.3.1` (the reference's `feature_layer_1`,
`feature_layer_2`, `depth_layer_1`, `depth_layer_2` keep their own digit); `kernel` is `weight`
(conv HWIO ↔ OIHW, dense (in, out) ↔ (out, in)), `scale` is `weight`, batch_stats `mean`/`var`
are `running_mean`/`running_var`, `embedding` is `weight`, `q_proj`/`k_proj`/`v_proj` are the
thirds of `in_proj_weight`/`in_proj_bias` in that order, the GRU's `weight_ih`/`weight_hh` are
transposed. `reference_layout(cfg)` lists the mapping; it is the only place that knows it.

Keys with no jparking counterpart: the buffers `lss_bev_model.{frustum,bev_res,bev_start_pos,
bev_dim}` are checked against the config (a mismatch is an error naming the config field),
`num_batches_tracked` is dropped, the BEV encoders' `layer4` (built, never run) is reported and
skipped, as is `bev_query` when the config fuses by "plus" or "concat". Anything else unexpected,
missing or mis-shaped is an error listing every such key.

torch is needed only to read or write `.ckpt`/`.pth` files (`pip install -e ".[torch]"`); the
mapping itself works on numpy arrays.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from jparking.config import Config, load_config, save_config
from jparking.errors import UserError


PREFIX = "parking_model."
BUFFERS = ("frustum", "bev_res", "bev_start_pos", "bev_dim")
BACKBONE = ("lss_bev_model", "cam_encoder", "backbone")
BACKBONE_KEY = "lss_bev_model.cam_encoder.backbone."
# Reference module names that end in a digit of their own (not a Sequential/ModuleList index).
_DIGIT_NAMES = re.compile(r"^((?:feature|depth)_layer_\d+)((?:_\d+)*)$")
_INDEXED = re.compile(r"^(.+?)((?:_\d+)+)$")
# A reference BEV encoder's layer4 block: built by the reference, never run.
_LAYER4 = re.compile(r"^(image|target)_res_encoder\.layer4\.")


class ConversionError(UserError):
    """A state dict that cannot be converted for this config (the message says why)."""


# ----------------------------------------------------------------------------------------------
# The mapping
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Leaf:
    """One jparking array and where it lives in the reference state dict."""

    collection: str  # "params" | "batch_stats"
    path: tuple[str, ...]  # flax path inside the collection
    shape: tuple[int, ...]  # flax shape
    key: str  # reference key (without `parking_model.`)
    kind: str  # "conv" (HWIO↔OIHW), "dense" (transpose), "copy", "qkv" (a third of in_proj_*)
    slot: int = 0  # q, k, v = 0, 1, 2 for kind "qkv"

    @property
    def torch_shape(self) -> tuple[int, ...]:
        s = self.shape
        if self.kind == "conv":
            return (s[3], s[2], s[0], s[1])
        if self.kind == "dense":
            return (s[1], s[0])
        if self.kind == "qkv":
            return (3 * s[1], s[0]) if len(s) == 2 else (3 * s[0],)
        return s

    def from_torch(self, value: np.ndarray) -> np.ndarray:
        if self.kind == "conv":
            return value.transpose(2, 3, 1, 0)
        if self.kind == "dense":
            return value.T
        if self.kind == "qkv":
            third = np.split(value, 3, axis=0)[self.slot]
            return third.T if third.ndim == 2 else third
        return value

    def to_torch(self, value: np.ndarray) -> np.ndarray:
        """The leaf's part of the reference tensor (for "qkv": its third, still to be stacked)."""
        if self.kind == "conv":
            return value.transpose(3, 2, 0, 1)
        if self.kind in ("dense", "qkv"):
            return value.T if value.ndim == 2 else value
        return value


def torch_module_path(flax_path: tuple[str, ...]) -> list[str]:
    """Flax module names → reference module path: `convs_1_0` → `convs.1.0`,
    `feature_layer_1_0` → `feature_layer_1.0`, `_blocks_12` → `_blocks.12`."""
    out: list[str] = []
    for name in flax_path:
        m = _DIGIT_NAMES.match(name) or _INDEXED.match(name)
        if m:
            out.append(m.group(1))
            out.extend(p for p in m.group(2).split("_") if p)
        else:
            out.append(name)
    return out


def _leaf(collection: str, path: tuple[str, ...], shape: tuple[int, ...]) -> Leaf:
    *mods, name = path
    module = ".".join(torch_module_path(tuple(mods)))
    if collection == "batch_stats":
        return Leaf(collection, path, shape, f"{module}.running_{name}", "copy")
    if mods and mods[-1] in ("q_proj", "k_proj", "v_proj"):
        attn = ".".join(torch_module_path(tuple(mods[:-1])))
        torch_leaf = "in_proj_weight" if name == "kernel" else "in_proj_bias"
        return Leaf(collection, path, shape, f"{attn}.{torch_leaf}", "qkv", ("q_proj", "k_proj", "v_proj").index(mods[-1]))
    if name == "kernel":
        return Leaf(collection, path, shape, f"{module}.weight", "conv" if len(shape) == 4 else "dense")
    if name in ("scale", "embedding"):
        return Leaf(collection, path, shape, f"{module}.weight", "copy")
    if name in ("weight_ih", "weight_hh"):  # GRU cell, stored (in, 3G)
        return Leaf(collection, path, shape, f"{module}.{name}", "dense")
    return Leaf(collection, path, shape, f"{module}.{name}", "copy")  # bias, pos_embed, bias_ih/hh


def check_convertible(cfg: Config) -> None:
    """Configs whose network cannot hold a reference checkpoint's weights with the same meaning."""
    m = cfg.model
    for name in ("backbone_width_scale", "backbone_depth_scale"):
        if getattr(m, name) != 1.0:
            raise ConversionError(f"model.{name} = {getattr(m, name)}: reference checkpoints need 1.0 "
                                  "(the scaled backbones exist only in jparking)")
    if m.memory_layout != "channels":
        raise ConversionError(f"model.memory_layout = '{m.memory_layout}': reference checkpoints are trained "
                              "with the 'channels' layout (each fused channel is a memory token)")


def reference_layout(cfg: Config) -> list[Leaf]:
    """Every leaf of the config's jparking variables with its reference key (no allocation)."""
    import jax
    from flax import traverse_util

    from jparking.models import init_variables

    abstract = jax.eval_shape(lambda: init_variables(cfg, jax.random.PRNGKey(0), batch_size=1))
    leaves = []
    for collection in ("params", "batch_stats"):
        flat = traverse_util.flatten_dict(abstract.get(collection, {}))
        leaves += [_leaf(collection, path, tuple(x.shape)) for path, x in sorted(flat.items())]
    return leaves


def _bn_modules(leaves: list[Leaf]) -> set[str]:
    return {leaf.key.rsplit(".", 1)[0] for leaf in leaves if leaf.collection == "batch_stats"}


# ----------------------------------------------------------------------------------------------
# Reference → jparking
# ----------------------------------------------------------------------------------------------


@dataclass
class ConversionReport:
    """What a conversion did besides mapping the weights."""

    converted: int = 0  # reference tensors mapped
    skipped: dict[str, list[str]] = field(default_factory=dict)  # reason -> keys

    def skip(self, reason: str, key: str) -> None:
        self.skipped.setdefault(reason, []).append(key)

    def summary(self) -> str:
        lines = [f"converted {self.converted} reference tensors"]
        for reason, keys in self.skipped.items():
            lines.append(f"skipped {len(keys)} {reason}: {_short_list(keys, 6)}")
        return "\n".join(lines)


def strip_prefix(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """A Lightning model's keys without `parking_model.` (other Lightning keys dropped); a bare
    state dict as it is."""
    if any(k.startswith(PREFIX) for k in state_dict):
        return {k[len(PREFIX):]: v for k, v in state_dict.items() if k.startswith(PREFIX)}
    return dict(state_dict)


def _short_list(keys, n: int = 20) -> str:
    keys = list(keys)
    more = f" ... and {len(keys) - n} more" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def detect_variant(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """The config values a reference state dict implies (for error hints)."""
    sd = strip_prefix(state_dict)
    out: dict[str, Any] = {}
    stem = sd.get(BACKBONE_KEY + "_conv_stem.weight")
    if stem is not None:
        out["model.backbone"] = {48: "efficientnet-b4", 32: "efficientnet-b0"}.get(int(np.shape(stem)[0]), "?")
    out["model.use_depth_distribution"] = any(k.startswith("lss_bev_model.cam_encoder.depth_layer") for k in sd)
    out["model.decoder_method"] = "gru" if "trajectory_decoder.join.0.weight" in sd else "transformer"
    return out


def _variant_hint(state_dict, cfg: Config) -> str:
    have = {"model.backbone": cfg.model.backbone, "model.use_depth_distribution": cfg.model.use_depth_distribution,
            "model.decoder_method": cfg.model.decoder_method}
    diff = {k: v for k, v in detect_variant(state_dict).items() if have.get(k) != v}
    if not diff:
        return ""
    sets = " ".join(f"--set {k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in diff.items())
    return f"\nThe checkpoint looks like a different variant than the config; try {sets}"


def reference_frustum(cfg: Config) -> np.ndarray:
    """The reference's `frustum` buffer (D, H/8, W/8, 3) of pixel (u, v) and depth d (jparking's
    `make_frustum` holds (u·d, v·d, d))."""
    from jparking.models.lift_splat import make_frustum

    f = make_frustum(tuple(cfg.data.image_size), cfg.model.bev_down_sample, cfg.model.d_bound).astype(np.float64)
    f[..., :2] /= f[..., 2:3]
    return f.astype(np.float32)


def check_buffers(sd: Mapping[str, Any], cfg: Config) -> None:
    """The reference's stored grid buffers against the config; a mismatch names the field."""
    m = cfg.model
    bounds = (("model.bev_x_bound", m.bev_x_bound), ("model.bev_y_bound", m.bev_y_bound),
              ("model.bev_z_bound", m.bev_z_bound))
    expect = {
        "bev_res": [b[2] for _, b in bounds],
        "bev_start_pos": [b[0] + b[2] / 2.0 for _, b in bounds],
        "bev_dim": list(m.bev_shape),
    }
    for buf, want in expect.items():
        got = np.asarray(sd[f"lss_bev_model.{buf}"], np.float64).reshape(-1)
        if got.shape != (3,):
            raise ConversionError(f"checkpoint buffer lss_bev_model.{buf} has shape {list(got.shape)}, expected [3]")
        for axis, ((name, bound), g, w) in enumerate(zip(bounds, got, want)):
            if not np.isclose(g, w, rtol=1e-5, atol=1e-6):
                raise ConversionError(
                    f"checkpoint buffer lss_bev_model.{buf}[{axis}] = {g:g} does not match the config's "
                    f"{name} = {list(bound)} (which gives {w:g}); set {name} to the checkpoint's BEV grid")
    frustum = np.asarray(sd["lss_bev_model.frustum"], np.float64)
    want = reference_frustum(cfg)
    if frustum.ndim != 4 or frustum.shape[-1] != 3:
        raise ConversionError(f"checkpoint buffer lss_bev_model.frustum has shape {list(frustum.shape)}, "
                              "expected (D, H/8, W/8, 3)")
    if frustum.shape[0] != want.shape[0]:
        raise ConversionError(f"checkpoint buffer lss_bev_model.frustum has {frustum.shape[0]} depth bins; the "
                              f"config's model.d_bound = {list(m.d_bound)} gives {want.shape[0]}")
    if frustum.shape[1:3] != want.shape[1:3]:
        raise ConversionError(
            f"checkpoint buffer lss_bev_model.frustum is {frustum.shape[1]}×{frustum.shape[2]} (an image of "
            f"{frustum.shape[1] * m.bev_down_sample}×{frustum.shape[2] * m.bev_down_sample}); the config's "
            f"data.image_size = {list(cfg.data.image_size)} gives {want.shape[1]}×{want.shape[2]}")
    if not np.allclose(frustum[..., 2], want[..., 2], rtol=1e-5, atol=1e-5):
        raise ConversionError(f"checkpoint buffer lss_bev_model.frustum has depth bins {np.unique(frustum[..., 2])[:4]}...; "
                              f"the config's model.d_bound = {list(m.d_bound)} gives {np.unique(want[..., 2])[:4]}...")
    if not np.allclose(frustum, want, rtol=1e-5, atol=1e-3):
        raise ConversionError("checkpoint buffer lss_bev_model.frustum has other pixel coordinates than the "
                              f"config's data.image_size = {list(cfg.data.image_size)} gives")


def from_reference(state_dict: Mapping[str, Any], cfg: Config) -> tuple[dict, ConversionReport]:
    """A reference state dict (Lightning prefix or bare; torch tensors or numpy arrays) →
    ({'params', 'batch_stats'} of numpy float32 arrays for `cfg`'s network, report)."""
    from flax import traverse_util

    check_convertible(cfg)
    sd = {k: _numpy(v) for k, v in strip_prefix(state_dict).items()}
    leaves = reference_layout(cfg)
    by_key: dict[str, list[Leaf]] = {}
    for leaf in leaves:
        by_key.setdefault(leaf.key, []).append(leaf)
    bn_modules = _bn_modules(leaves)
    report = ConversionReport()

    missing_buffers = [f"lss_bev_model.{b}" for b in BUFFERS if f"lss_bev_model.{b}" not in sd]
    missing = missing_buffers + sorted(k for k in by_key if k not in sd)
    unexpected, misshaped = [], []
    for key, value in sd.items():
        if key in by_key:
            want = by_key[key][0].torch_shape
            if tuple(value.shape) != want:
                misshaped.append(f"{key} {list(value.shape)} (expected {list(want)})")
        elif key.startswith("lss_bev_model.") and key.split(".", 1)[1] in BUFFERS:
            pass
        elif key.endswith(".num_batches_tracked") and key.rsplit(".", 1)[0] in bn_modules:
            pass
        elif _LAYER4.match(key):
            report.skip("unused ResNet layer4 tensors (built by the reference, never run)", key)
        elif key.startswith("bev_query.") and cfg.model.fusion_method != "query":
            report.skip(f"bev_query tensors (unused with model.fusion_method = '{cfg.model.fusion_method}')", key)
        else:
            unexpected.append(key)
    if missing or unexpected or misshaped:
        parts = [f"the state dict does not fit the network of this config ({cfg.model.backbone}, "
                 f"depth distribution {cfg.model.use_depth_distribution}, fusion {cfg.model.fusion_method}, "
                 f"decoder {cfg.model.decoder_method}):"]
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if keys:
                parts.append(f"  {len(keys)} {what} key(s): {_short_list(keys)}")
        raise ConversionError("\n".join(parts) + _variant_hint(sd, cfg))
    check_buffers(sd, cfg)

    flat: dict[str, dict[tuple[str, ...], np.ndarray]] = {"params": {}, "batch_stats": {}}
    for key, group in by_key.items():
        for leaf in group:
            flat[leaf.collection][leaf.path] = np.ascontiguousarray(leaf.from_torch(sd[key]), dtype=np.float32)
        report.converted += 1
    variables = {c: traverse_util.unflatten_dict(v) for c, v in flat.items()}
    return variables, report


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu()
        if value.dtype.is_floating_point:
            value = value.float()
        return value.numpy()
    return np.asarray(value)


# ----------------------------------------------------------------------------------------------
# jparking → reference
# ----------------------------------------------------------------------------------------------


def _layer4_state(cfg: Config) -> dict[str, np.ndarray]:
    """The two encoders' never-run layer4 blocks, as a freshly built reference holds them but
    deterministic (zero convs, identity BN), so the reference's strict `load_state_dict` accepts
    the state dict."""
    cin = cfg.model.bev_encoder_channels[-1]
    c = 2 * cin
    out: dict[str, np.ndarray] = {}

    def bn(name):
        out.update({f"{name}.weight": np.ones(c, np.float32), f"{name}.bias": np.zeros(c, np.float32),
                    f"{name}.running_mean": np.zeros(c, np.float32), f"{name}.running_var": np.ones(c, np.float32),
                    f"{name}.num_batches_tracked": np.zeros((), np.int64)})

    for enc in ("image_res_encoder", "target_res_encoder"):
        for b in (0, 1):
            p = f"{enc}.layer4.{b}"
            out[f"{p}.conv1.weight"] = np.zeros((c, cin if b == 0 else c, 3, 3), np.float32)
            bn(f"{p}.bn1")
            out[f"{p}.conv2.weight"] = np.zeros((c, c, 3, 3), np.float32)
            bn(f"{p}.bn2")
            if b == 0:
                out[f"{p}.downsample.0.weight"] = np.zeros((c, cin, 1, 1), np.float32)
                bn(f"{p}.downsample.1")
    return out


def reference_buffers(cfg: Config) -> dict[str, np.ndarray]:
    """The reference's `lss_bev_model` grid buffers for `cfg` (as its code computes them)."""
    m = cfg.model
    bounds = (m.bev_x_bound, m.bev_y_bound, m.bev_z_bound)
    return {
        "lss_bev_model.bev_res": np.array([b[2] for b in bounds], np.float32),
        "lss_bev_model.bev_start_pos": np.array([b[0] + b[2] / 2.0 for b in bounds], np.float32),
        "lss_bev_model.bev_dim": np.array(m.bev_shape, np.int64),
        "lss_bev_model.frustum": reference_frustum(cfg),
    }


def to_torch_state_dict(variables: Mapping[str, Any], cfg: Config, *, layer4: bool = True,
                        prefix: str = "") -> dict[str, np.ndarray]:
    """jparking variables → a reference-format state dict of numpy arrays (keys as the
    reference's `ParkingModelReal.state_dict()`, `prefix` prepended; `parking_model.` for a
    Lightning checkpoint). With `layer4`, the never-run ResNet layer4 blocks are filled in
    (zeros) so the reference loads it strictly; BN `num_batches_tracked` are 0."""
    import jax
    from flax import traverse_util

    check_convertible(cfg)
    host = jax.device_get(variables)
    flat = {c: traverse_util.flatten_dict(host.get(c, {})) for c in ("params", "batch_stats")}
    leaves = reference_layout(cfg)
    got_paths = {(c, p) for c, f in flat.items() for p in f}
    want_paths = {(leaf.collection, leaf.path) for leaf in leaves}
    if got_paths != want_paths:
        miss = sorted("/".join(p) for _, p in want_paths - got_paths)
        extra = sorted("/".join(p) for _, p in got_paths - want_paths)
        raise ConversionError(f"the variables do not fit the config's network: missing {_short_list(miss)}; "
                              f"unexpected {_short_list(extra)}")
    out: dict[str, np.ndarray] = dict(reference_buffers(cfg))
    qkv: dict[str, list] = {}
    for leaf in leaves:
        value = np.asarray(flat[leaf.collection][leaf.path], np.float32)
        if tuple(value.shape) != leaf.shape:
            raise ConversionError(f"{leaf.collection}/{'/'.join(leaf.path)} has shape {list(value.shape)}, "
                                  f"the config's network expects {list(leaf.shape)}")
        if leaf.kind == "qkv":
            qkv.setdefault(leaf.key, [None] * 3)[leaf.slot] = leaf.to_torch(value)
        else:
            out[leaf.key] = np.ascontiguousarray(leaf.to_torch(value))
    for key, parts in qkv.items():
        out[key] = np.ascontiguousarray(np.concatenate(parts, axis=0))
    for module in _bn_modules(leaves):
        out[f"{module}.num_batches_tracked"] = np.zeros((), np.int64)
    if layer4:
        out.update(_layer4_state(cfg))
    return {prefix + k: v for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# EfficientNet ImageNet weights (efficientnet_pytorch format)
# ----------------------------------------------------------------------------------------------

# efficientnet_pytorch tensors past the reference's truncation: the classifier head.
_BACKBONE_HEAD = ("_conv_head.", "_bn1.", "_fc.")


def load_backbone_weights(variables: Mapping[str, Any], weights: str | Path | Mapping[str, Any],
                          cfg: Config) -> tuple[dict, ConversionReport]:
    """Replace the camera backbone of `variables` by an `efficientnet_pytorch` state dict
    (a file such as efficientnet-b4-6ed6700e.pth, or the dict itself; keys `_conv_stem.weight`,
    `_blocks.N...`). The blocks past the truncation and the classifier head are reported and
    skipped; a missing or mis-shaped backbone key is an error. Returns (new variables, report)."""
    import jax
    from flax import traverse_util

    check_convertible(cfg)
    sd = read_state_dict(weights) if isinstance(weights, (str, Path)) else dict(weights)
    sd = {k: _numpy(v) for k, v in sd.items()}
    for p in (PREFIX + BACKBONE_KEY, BACKBONE_KEY, "backbone.", "module."):
        if sd and all(k.startswith(p) for k in sd):
            sd = {k[len(p):]: v for k, v in sd.items()}
    leaves = [leaf for leaf in reference_layout(cfg) if leaf.path[:3] == BACKBONE]
    keep = {leaf.key[len(BACKBONE_KEY):]: leaf for leaf in leaves}
    kept_blocks = {int(m.group(1)) for k in keep if (m := re.match(r"_blocks\.(\d+)\.", k))}
    bn_modules = {k.rsplit(".", 1)[0] for k in keep if k.endswith(".running_mean")}
    report = ConversionReport()
    unexpected, misshaped = [], []
    for key, value in sd.items():
        if key in keep:
            if tuple(value.shape) != keep[key].torch_shape:
                misshaped.append(f"{key} {list(value.shape)} (expected {list(keep[key].torch_shape)})")
        elif key.endswith(".num_batches_tracked") and key.rsplit(".", 1)[0] in bn_modules:
            pass
        elif key.startswith(_BACKBONE_HEAD):
            report.skip("classifier-head tensors (past the truncation)", key)
        elif (m := re.match(r"_blocks\.(\d+)\.", key)) and int(m.group(1)) > max(kept_blocks):
            report.skip(f"tensors of blocks past block {max(kept_blocks)} (the truncation)", key)
        else:
            unexpected.append(key)
    missing = sorted(k for k in keep if k not in sd)
    if missing or unexpected or misshaped:
        parts = [f"the backbone weights do not fit model.backbone = {cfg.model.backbone}:"]
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if keys:
                parts.append(f"  {len(keys)} {what} key(s): {_short_list(keys)}")
        raise ConversionError("\n".join(parts))
    host = jax.device_get(variables)
    flat = {c: dict(traverse_util.flatten_dict(host.get(c, {}))) for c in ("params", "batch_stats")}
    for key, leaf in keep.items():
        flat[leaf.collection][leaf.path] = np.ascontiguousarray(leaf.from_torch(sd[key]), dtype=np.float32)
        report.converted += 1
    return {c: traverse_util.unflatten_dict(v) for c, v in flat.items()}, report


# ----------------------------------------------------------------------------------------------
# Files and run directories
# ----------------------------------------------------------------------------------------------


# Globals a checkpoint may name and that the reader resolves to the real object: tensor and
# storage rebuilding, containers, torch's device/size/dtype types, numpy arrays and scalars, and
# a few value types of the standard library. Nothing here runs code of the file's choosing.
_SAFE_GLOBALS = {
    ("collections", "OrderedDict"), ("collections", "defaultdict"),
    ("torch._utils", "_rebuild_tensor"), ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_tensor_v3"), ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"), ("torch._utils", "_rebuild_device_tensor_from_numpy"),
    ("torch", "Size"), ("torch", "device"), ("torch._tensor", "_rebuild_from_type_v2"),
    ("torch", "Tensor"), ("torch.nn.parameter", "Parameter"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "bytearray"), ("builtins", "slice"),
    ("builtins", "complex"), ("builtins", "range"),
    ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
    ("datetime", "datetime"), ("datetime", "date"), ("datetime", "time"), ("datetime", "timedelta"),
    ("pathlib", "PosixPath"), ("pathlib", "WindowsPath"), ("pathlib", "PurePosixPath"),
    ("pathlib", "PureWindowsPath"),
}
_NUMPY_DTYPES = re.compile(r"^numpy(\._core|\.core)?(\.multiarray)?$")


class CheckpointRefused(ConversionError):
    """The file would run code to rebuild one of its objects; nothing of it was run."""


class _RefusingType(type):
    """Metaclass of the stand-ins: building one by a call (pickle's REDUCE: `f(*args)`, the
    way a file runs a function) is refused; NEWOBJ + BUILD (how plain instances are pickled)
    makes an inert object holding the pickled state."""

    def __call__(cls, *args, **kwargs):
        raise CheckpointRefused(f"the file calls {cls.pickled_name}{_short_args(args)} to rebuild an object; "
                                "refused (only tensors, containers and plain instances are read), nothing was run")


class StandIn(metaclass=_RefusingType):
    """An inert object in place of an instance of a class the reader does not import
    (`pickled_name`, e.g. "utils.config.Configuration"); `state` is what the file stored."""

    pickled_name = "?"

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.state = None
        return obj

    def __setstate__(self, state):
        object.__setattr__(self, "state", state)

    def __repr__(self):
        return f"<stand-in for {self.pickled_name}>"


def _short_args(args) -> str:
    text = repr(args if len(args) != 1 else args[0])
    return f"({text[:120]}{'...' if len(text) > 120 else ''})"


def _stand_in(module: str, name: str) -> type:
    return _RefusingType(name, (StandIn,), {"pickled_name": f"{module}.{name}", "__module__": "jparking.stand_in"})


def _restricted_pickle_module():
    """A pickle module for torch.load whose Unpickler resolves only `_SAFE_GLOBALS` (and torch
    dtypes, and numpy dtype classes); every other global becomes a `StandIn` type, so the file's
    own classes are never imported and none of its functions can be called."""
    import pickle
    import types

    import torch

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if (module, name) in _SAFE_GLOBALS:
                return super().find_class(module, name)
            if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
                return getattr(torch, name)
            if _NUMPY_DTYPES.match(module) and name.endswith("DType"):  # numpy >= 1.25 dtype classes
                import numpy
                return getattr(numpy.dtypes, name, None) or _stand_in(module, name)
            return _stand_in(module, name)

    def load(file, **kwargs):
        return Unpickler(file, **kwargs).load()

    mod = types.ModuleType("jparking_restricted_pickle")
    mod.Unpickler, mod.load, mod.UnpicklingError = Unpickler, load, pickle.UnpicklingError
    mod.__name__ = "jparking_restricted_pickle"
    return mod


@dataclass
class ReferenceCheckpoint:
    """What `read_checkpoint` found: the state dict, the hyper-parameters as plain data (None
    when the file has none) and the other top-level fields of a Lightning checkpoint (epoch,
    global_step, pytorch-lightning_version, ...; tensors and optimizer states left out)."""

    state_dict: dict[str, Any]
    hyper_parameters: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)


def _plain(x):
    """Plain data (dicts, lists, str, numbers, bool, None) of an unpickled object: a stand-in
    becomes its stored state (a dataclass's fields), a torch.device its string, a tensor or
    array its list of values (only when small)."""
    if isinstance(x, StandIn):
        state = x.state
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}  # (dict, slots) state
        return _plain(state) if isinstance(state, dict) else repr(x)
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [_plain(v) for v in x]
    if x is None or isinstance(x, (str, bool, int, float)):
        return x
    if hasattr(x, "tolist") and getattr(x, "size", lambda: 0) and np.size(np.asarray(x)) <= 16:
        return x.tolist()
    return str(x)


def read_checkpoint(path: str | Path) -> ReferenceCheckpoint:
    """Read a reference checkpoint without running anything from it: a Lightning `.ckpt` as the
    reference's training writes it (`state_dict`, `hyper_parameters = {"cfg": <its
    Configuration>}`, optimizer states, callbacks ...) or a bare state dict.

    The file is unpickled with a restricted unpickler: tensors, containers and a few value types
    are rebuilt, any other class becomes an inert `StandIn` holding its pickled state (never
    imported), and a file that would call a function to rebuild an object (a pickle `__reduce__`,
    the way a malicious file runs a command) is refused with `CheckpointRefused`.
    """
    try:
        import torch
    except ImportError:
        raise ConversionError("reading a PyTorch checkpoint needs torch: pip install -e \".[torch]\" "
                              "(on a CPU machine install torch==2.13.0 first)") from None
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=False,
                         pickle_module=_restricted_pickle_module())
    except CheckpointRefused as e:
        raise CheckpointRefused(f"{path}: {e}") from None
    except Exception as e:  # a truncated, corrupt or non-torch file
        cause = " ".join(str(e).split()) or "no message"
        raise ConversionError(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: "
                              f"{cause[:600]})") from None
    hyper, meta = None, {}
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        if isinstance(obj.get("hyper_parameters"), Mapping):
            hyper = _plain(obj["hyper_parameters"])
        meta = {k: _plain(v) for k, v in obj.items()
                if k not in ("state_dict", "hyper_parameters", "optimizer_states", "lr_schedulers",
                             "callbacks", "loops")}
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(k, str) for k in obj):
        raise ConversionError(f"{path}: expected a state dict or a Lightning checkpoint with 'state_dict', "
                              f"got {type(obj).__name__}")
    bad = sorted(k for k, v in obj.items() if not isinstance(v, torch.Tensor))
    if bad:
        raise ConversionError(f"{path}: state dict entries that are not tensors: {_short_list(bad)}")
    return ReferenceCheckpoint(dict(obj), hyper, meta)


def read_state_dict(path: str | Path) -> dict[str, Any]:
    """A torch file's state dict: a Lightning checkpoint's `state_dict` or a bare state dict
    (`read_checkpoint`: nothing in the file runs)."""
    return read_checkpoint(path).state_dict


def _same(a, b) -> bool:
    number = (int, float)
    if isinstance(a, number) and isinstance(b, number) and not isinstance(a, bool) and not isinstance(b, bool):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def hyper_parameter_differences(hyper: Mapping[str, Any] | None, cfg: Config) -> list[str]:
    """Where a reference checkpoint's hyper-parameters (its `cfg`, as `read_checkpoint` gives
    it) disagree with `cfg` on the network or its input and token format: one line per
    reference key, naming the jparking field. Paths and training settings are not compared."""
    from jparking.config import REFERENCE_KEYS

    ref = (hyper or {}).get("cfg")
    if not isinstance(ref, Mapping):
        return []
    out = []
    for key, value in sorted(ref.items()):
        stored = value
        if key == "process_dim" and isinstance(value, list) and len(value) == 2:
            value, section, name = value[::-1], "data", "image_size"  # [width, height] -> (H, W)
        elif key in REFERENCE_KEYS and key not in ("data_dir", "training_dir", "validation_dir", "num_workers"):
            section, name = REFERENCE_KEYS[key]
            if section not in ("data", "model"):  # what the weights mean, not how they were trained
                continue
        else:
            continue
        have = _plain(getattr(getattr(cfg, section), name))
        if not _same(have, value):
            order = " (process_dim is [width, height])" if key == "process_dim" else ""
            out.append(f"{key} = {stored!r} in the checkpoint, {section}.{name} = {have!r} in the config{order}")
    return out


def write_run(out_dir: str | Path, cfg: Config, variables: Mapping[str, Any]) -> Path:
    """A jparking run directory holding `variables` as step 0: `config.yaml` and
    `checkpoints/latest/0/{variables,train,meta}` (the optimizer state freshly initialised), so
    `load_for_inference`, evaluate.py and `train.py --workdir` (which resumes, i.e. fine-tunes)
    all accept it. Refuses a directory that already holds checkpoints."""
    import jax
    import jax.numpy as jnp

    from jparking.train.checkpoint import RunCheckpoints
    from jparking.train.optim import make_optimizer
    from jparking.train.state import initial_state

    out = Path(out_dir)
    if (out / "checkpoints").exists() and any((out / "checkpoints").iterdir()):
        raise ConversionError(f"{out / 'checkpoints'} already exists; choose a new --out directory")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    variables = jax.tree.map(jnp.asarray, {"params": variables["params"],
                                           "batch_stats": variables.get("batch_stats", {})})
    state = initial_state(cfg, make_optimizer(cfg.train, 1), variables)  # the trainer's own step 0
    meta = {"step": 0, "epoch": 0, "data_state": None, "val_loss": None}
    ckpts = RunCheckpoints(out, cfg.train.keep_best)
    try:
        ckpts.save_latest(0, state.variables, state.train_part(), meta)
        ckpts.wait()
    finally:
        ckpts.close()
    return out


def save_torch(state_dict: Mapping[str, np.ndarray], path: str | Path, lightning: bool = True) -> None:
    """Write a state dict of numpy arrays with torch.save (Lightning layout: {'state_dict': ...})."""
    import torch

    tensors = {k: torch.from_numpy(np.array(v)) for k, v in state_dict.items()}
    torch.save({"state_dict": tensors} if lightning else tensors, str(path))


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Convert PyTorch ParkingE2E checkpoints to jparking runs and back.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--torch-ckpt", help="reference checkpoint: Lightning .ckpt or a bare state dict")
    src.add_argument("--backbone-weights",
                     help="efficientnet_pytorch ImageNet weights (.pth): a fresh run with a pretrained backbone")
    src.add_argument("--to-torch", action="store_true", help="the reverse: --workdir run -> a reference .ckpt")
    ap.add_argument("--config", default="configs/parkinge2e.yaml",
                    help="config the checkpoint belongs to (default: the reference B4 defaults)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config value (repeatable), e.g. model.backbone=efficientnet-b0")
    ap.add_argument("--out", required=True, help="run directory to write (or the .ckpt file with --to-torch)")
    ap.add_argument("--workdir", help="with --to-torch: the jparking run to read")
    ap.add_argument("--checkpoint", default="best", help="with --to-torch: best, latest or a step directory")
    ap.add_argument("--bare", action="store_true", help="with --to-torch: a bare state dict, no Lightning prefix")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    try:
        if args.to_torch:
            if not args.workdir:
                ap.error("--to-torch needs --workdir")
            from jparking.train.checkpoint import load_for_inference

            cfg, variables = load_for_inference(args.workdir, args.checkpoint)
            sd = to_torch_state_dict(variables, cfg, prefix="" if args.bare else PREFIX)
            save_torch(sd, args.out, lightning=not args.bare)
            print(f"wrote {len(sd)} tensors to {args.out}")
            return 0
        cfg = load_config(args.config, args.set)
        if args.torch_ckpt:
            ckpt = read_checkpoint(args.torch_ckpt)
            for line in hyper_parameter_differences(ckpt.hyper_parameters, cfg):
                print(f"warning: {args.torch_ckpt}: {line}", file=sys.stderr)
            variables, report = from_reference(ckpt.state_dict, cfg)
        else:
            import jax

            from jparking.models import init_variables

            variables = init_variables(cfg, jax.random.split(jax.random.PRNGKey(cfg.train.seed))[0])
            variables, report = load_backbone_weights(variables, args.backbone_weights, cfg)
        print(report.summary())
        out = write_run(args.out, cfg, variables)
        print(f"wrote {out / 'config.yaml'} and {out / 'checkpoints/latest/0'}")
    except (FileNotFoundError, UserError) as e:  # ConversionError, ConfigError; anything else is a bug
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
