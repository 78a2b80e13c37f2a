"""Configuration: frozen, nested dataclasses with one source of defaults.

A YAML file in ``configs/`` holds any subset of the sections below (``data``, ``model``,
``train``, ``sim``, ``eval``) and is merged over these defaults. The reference's own flat
``training_real.yaml`` loads too (see ``REFERENCE_KEYS``). Every value is checked against its
declared type and range when the dataclass is built, and a bad one stops with a
``ConfigError`` naming the key, its value and what was expected. A key renamed since an
earlier version (``RENAMED_KEYS``) still loads, with a warning naming its new name.

Usage::

    cfg = load_config("configs/tiny.yaml", overrides=["train.batch_size=4"])
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from jparking.errors import UserError
from jparking.geometry import CAMERAS

log = logging.getLogger(__name__)


class ConfigError(UserError):
    """A configuration key has a value that cannot be used."""


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------


# DataConfig fields that say where the data lies and how it is loaded: no jitted program reads
# them (programs cached by config ignore them).
DATA_LOADER_FIELDS = ("data_dir", "num_workers", "prefetch_buffer", "read_threads", "on_bad_sample", "mirror_prob",
                      "color_jitter")


@dataclass(frozen=True)
class DataConfig:
    """Dataset layout, trajectory tokens and the input pipeline (docs/design.md §2–3)."""

    # Where the dataset lives (reference layout: <data_dir>/<split>/<scene>/<task>). An empty
    # string means "<workdir>/data", generated from the simulator when `source` is synthetic.
    data_dir: str = ""
    # Folder names of the training and validation splits under data_dir (reference
    # `training_dir`, `validation_dir`); the simulator writes its splits under these names too.
    train_split: str = "train"
    val_split: str = "val"
    # "synthetic": generate the dataset with jparking.sim when data_dir holds none;
    # "directory": data_dir must already hold a dataset.
    source: Literal["synthetic", "directory"] = "directory"
    # Network input size (H, W) after a nearest-neighbour resize (reference `process_dim`).
    image_size: tuple[int, int] = (256, 256)
    # Ground-truth waypoint k of frame j is frame min(j + stride*(1+k), last).
    traj_downsample_stride: int = 3
    # Make a sample of every k-th frame of a task only (1: every frame, as the reference). The
    # waypoints still come from every frame; neighbouring frames 10 cm apart are near-duplicates.
    frame_step: int = 1
    # Waypoints per sample (reference `autoregressive_points`).
    num_points: int = 30
    # Items per waypoint in the token sequence: 2 = (x, y), 3 = (x, y, progress).
    item_number: int = 2
    # Token bins over [-xy_max, xy_max] (reference `token_nums`).
    token_nums: int = 1200
    # Special tokens after the bins: BOS, EOS, PAD (reference `append_token`). Only 3 is
    # accepted: the field is kept so that the reference's configs load.
    append_token: int = 3
    # Half-range of the token grid in metres.
    xy_max: float = 12.0
    # ImageNet normalisation applied after scaling pixels to [0, 1].
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    # What the network does with each camera image after that normalisation: "imagenet" nothing
    # more (the reference); "per_image" standardises it by its own mean and standard deviation
    # over its pixels and channels, z = (x − mean) / (std + 1e-3), so that a dark, low-contrast
    # view (an underground garage) reaches the encoder at the contrast of a sunlit one. Applied
    # in the model (models.parking_model.normalise_images): training, evaluation and exports alike.
    image_norm: Literal["imagenet", "per_image"] = "imagenet"
    # Decode worker processes of the grain pipeline (0: decode in the main process).
    num_workers: int = 2
    # Batches buffered ahead of the training step: by each worker process, and by the decoding
    # threads of each process (grain's ReadOptions.prefetch_buffer_size; its default of 500
    # elements would be 500 batches here, ~25 GB at 256x256 x 16).
    prefetch_buffer: int = 2
    # Threads decoding samples in each process (grain's ReadOptions.num_threads; OpenCV releases
    # the GIL, so threads decode in parallel).
    read_threads: int = 2
    # What a bad sample does: "skip" counts and logs it, "error" stops with its reason.
    on_bad_sample: Literal["skip", "error"] = "skip"
    # Training only: the probability that a sample is seen mirrored across the car's axis
    # (y -> -y: images flipped left-right, left and right cameras swapped, the rig, target,
    # waypoints, progress sign, depth and BEV labels mirrored with them; docs/design.md §5),
    # drawn anew for every sample of every epoch from (train.seed, its position in the run).
    mirror_prob: float = 0.0
    # Training only: photometric jitter strength j in [0, 1). Each camera image of a sample has
    # its brightness, contrast and saturation scaled by factors drawn uniformly from
    # [1 - j, 1 + j] (docs/design.md §5), drawn like the mirror from (train.seed, its position).
    # 0: off (the reference's recipe has no augmentation).
    color_jitter: float = 0.0

    def __post_init__(self):
        for name in ("train_split", "val_split"):
            split = getattr(self, name)
            if not split or split in (".", "..") or "/" in split or "\\" in split:
                _fail(self, name, split, "the name of a folder under data_dir (no path separators)")
        if self.train_split == self.val_split:
            _fail(self, "val_split", self.val_split, f"a folder other than train_split '{self.train_split}'")
        _positive(self, "traj_downsample_stride", "num_points", "token_nums", "frame_step")
        _nonnegative(self, "num_workers", "prefetch_buffer")
        _positive(self, "read_threads")
        _in(self, "item_number", (2, 3))
        _in(self, "image_norm", ("imagenet", "per_image"))
        if not 0.0 <= self.mirror_prob <= 1.0:
            _fail(self, "mirror_prob", self.mirror_prob, "a probability in [0, 1]")
        if not 0.0 <= self.color_jitter < 1.0:
            _fail(self, "color_jitter", self.color_jitter, "a strength in [0, 1)")
        if self.append_token != 3:
            _fail(self, "append_token", self.append_token, "3 (BOS, EOS, PAD)")
        if not self.xy_max > 0:
            _fail(self, "xy_max", self.xy_max, "a positive number of metres")
        if min(self.image_size) <= 0:
            _fail(self, "image_size", self.image_size, "two positive integers (H, W)")
        if any(s <= 0 for s in self.image_std):
            _fail(self, "image_std", self.image_std, "three positive numbers")

    @property
    def bos(self) -> int:
        return self.token_nums

    @property
    def eos(self) -> int:
        return self.token_nums + 1

    @property
    def pad(self) -> int:
        return self.token_nums + 2

    @property
    def vocab_size(self) -> int:
        return self.token_nums + self.append_token

    @property
    def seq_len(self) -> int:
        """Length of a full token sequence: BOS + items + EOS + PAD (63 for the defaults)."""
        return self.item_number * self.num_points + self.append_token


@dataclass(frozen=True)
class ModelConfig:
    """The ParkingE2E network (docs/design.md §4). Every size of every component comes from here."""

    # Camera backbone, truncated at stride 16 (docs/design.md §4.1).
    backbone: Literal["efficientnet-b4", "efficientnet-b0"] = "efficientnet-b4"
    # Scales the backbone's channels and repeats beyond the named variant (1.0 = the variant;
    # <1 gives a CPU-sized network, which cannot load reference weights).
    backbone_width_scale: float = 1.0
    backbone_depth_scale: float = 1.0
    # Drop-connect rate of the last backbone block (scaled by block index), training only.
    drop_connect_rate: float = 0.2
    # Channels of the camera BEV feature (reference `bev_encoder_in_channel`).
    bev_channels: int = 64
    # Channels of each ASPP branch in the camera head.
    aspp_channels: int = 64
    # ASPP dilation rates of the camera head.
    aspp_rates: tuple[int, int, int] = (12, 24, 36)
    # Dropout after the ASPP projection (training only).
    aspp_dropout: float = 0.5
    # BEV grid (min, max, resolution) in metres, ego frame (docs/design.md §4.3).
    bev_x_bound: tuple[float, float, float] = (-10.0, 10.0, 0.1)
    bev_y_bound: tuple[float, float, float] = (-10.0, 10.0, 0.1)
    bev_z_bound: tuple[float, float, float] = (-10.0, 10.0, 20.0)
    # Depth bins (start, stop, step) in metres of the frustum.
    d_bound: tuple[float, float, float] = (0.5, 12.5, 0.25)
    # Stride of the camera feature map w.r.t. the input image (reference `bev_down_sample`).
    # Only 8 is accepted (the camera head's output stride): kept so the reference's configs load.
    bev_down_sample: int = 8
    # Predict a per-pixel depth distribution (a second camera head) instead of copying the
    # feature to every depth bin.
    use_depth_distribution: bool = False
    # Side of the square the BEV map is resized to before the BEV encoders.
    bev_encoder_size: int = 256
    # Channels of the ResNet-18 stem and of layers 1-3 of the BEV encoders.
    bev_encoder_channels: tuple[int, int, int] = (64, 128, 256)
    # Half-side in metres of the square of ones in the target heat map.
    target_range: float = 1.4
    # Shape of the ones in the target heat map: "square" (the reference: ±target_range around the
    # target point) or "oriented": the region a car parked at the target covers, from
    # target_range behind the rear axle to target_length ahead of it along the parked heading,
    # ±target_range across it, so that the slot's orientation is part of the target; or
    # "square_coverage": the square around the target point itself, each cell holding the share
    # of its area inside it, so that the map tells the target finer than its cell.
    target_shape: Literal["square", "oriented", "square_coverage"] = "square"
    target_length: float = 3.7
    # Jitter the target cell in training by trunc(u·2T − T) cells per axis, u ~ U[0, 1),
    # T = int(target_noise_threshold / BEV resolution) (the reference's rule). With T = 1 that is
    # always 0: on a 0.4 m grid the default 0.5 m jitters nothing; 1.2 m gives up to ±2 cells.
    add_noise_to_target: bool = True
    target_noise_threshold: float = 0.5
    # Training only (jparking's; 0 is the reference): the probability that a training sample's
    # target map is all zeros, so that for that sample the plan to the slot can come from the
    # images alone and the camera path must carry the slot to the decoder (modality dropout;
    # docs/design.md §4.4). Evaluation and planning always see the target.
    target_dropout: float = 0.0
    # How target and camera BEV features are fused: transformer "query", "plus" or "concat".
    fusion_method: Literal["query", "plus", "concat"] = "query"
    # Target-query transformer (docs/design.md §4.5): width, heads, layers, feed-forward, dropout.
    query_en_dim: int = 256
    query_en_heads: int = 4
    query_en_layers: int = 4
    query_en_ff: int = 2048
    query_en_dropout: float = 0.05
    # Trajectory decoder: "transformer" (tokens) or the "gru" baseline (docs/design.md §4.9).
    decoder_method: Literal["transformer", "gru"] = "transformer"
    tf_de_dim: int = 256
    tf_de_heads: int = 4
    tf_de_layers: int = 4
    tf_de_ff: int = 2048
    tf_de_dropout: float = 0.1
    # Dropout after token + positional embedding.
    tf_de_embed_dropout: float = 0.05
    # Memory tokens of the trajectory decoder: "channels" (the reference's layout: each fused
    # channel is a token whose features are the cells) or "cells" (each cell is a token).
    memory_layout: Literal["channels", "cells"] = "channels"
    # GRU baseline sizes: MLP hidden widths and the GRU hidden size.
    gru_mlp: tuple[int, int] = (512, 256)
    gru_hidden: int = 3000
    # Compute dtype: "bfloat16" keeps float32 params and float32 softmax/norms.
    dtype: Literal["float32", "bfloat16"] = "float32"
    # Kernels of every convolution and BatchNorm (jparking/kernels): "xla", XLA's own
    # operations (GPU, TPU); "cpu", hand-written backward passes and a shifted-slice depthwise
    # convolution, several times faster on XLA's CPU backend; "auto", "cpu" on the CPU backend
    # with one device per process and "xla" otherwise, resolved when a run starts and written
    # resolved into its config.yaml.
    # Same results to float rounding; the parameters do not depend on it.
    kernels: Literal["auto", "xla", "cpu"] = "auto"
    # An auxiliary BEV segmentation head (jparking's, not the reference's: off keeps its network
    # and parameter tree): 3x3 conv, BN, ReLU, 1x1 conv on the camera BEV map, predicting each
    # cell's label (free, occupied, target slot) of the simulator's bev_gt maps; trained with
    # weight train.bev_seg_weight, scored in validation (docs/metrics.md).
    bev_seg_head: bool = False
    # An auxiliary target-heading head (jparking's, likewise off in the reference's network): a
    # 1x1 conv to 8 channels, flatten, Dense 64, ReLU, Dense 2 on the fused BEV map the decoder
    # reads, predicting (cos, sin) of the parked heading in the ego frame, the one thing the
    # square target leaves to the cameras; trained with weight train.heading_weight, its angle
    # error scored in validation (docs/metrics.md). The planner does not read it.
    heading_head: bool = False
    # What the heading head reads (jparking's): "fused", the map above, where the target's
    # position already tells much of the heading; "camera", the camera path's encoded map before
    # the target is fused in, so that only the images can answer; "image", the camera features
    # before the lift (the four cameras' maps stacked). From the images alone the target's row is
    # unknown (the rows either side of the aisle point opposite ways), so those two predict the
    # slot's axis, (cos 2ψ, sin 2ψ) (docs/design.md §4.7).
    heading_head_input: Literal["fused", "camera", "image"] = "fused"
    # Image tokens in the decoder's memory (jparking's; off in the reference's network): one token
    # per camera from its features before the lift (a 1x1 conv to 8 channels, flatten, Dense to
    # tf_de_dim, a learned camera embedding, LayerNorm), after the fused map's tokens, so that
    # what the images show reaches the decoder without passing through the lift, the BEV encoder
    # and the target-query fusion (docs/design.md §4.6). Needs memory_layout: cells.
    image_tokens: bool = False

    def __post_init__(self):
        _positive(self, "bev_channels", "aspp_channels", "bev_down_sample", "bev_encoder_size",
                  "query_en_dim", "query_en_heads", "query_en_layers", "query_en_ff",
                  "tf_de_dim", "tf_de_heads", "tf_de_layers", "tf_de_ff", "gru_hidden")
        for name in ("backbone_width_scale", "backbone_depth_scale"):
            if not getattr(self, name) > 0:
                _fail(self, name, getattr(self, name), "a positive scale")
        for name in ("drop_connect_rate", "aspp_dropout", "query_en_dropout", "tf_de_dropout",
                     "tf_de_embed_dropout", "target_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                _fail(self, name, getattr(self, name), "a probability in [0, 1)")
        for name in ("bev_x_bound", "bev_y_bound", "bev_z_bound", "d_bound"):
            lo, hi, res = getattr(self, name)
            if not (res > 0 and hi > lo):
                _fail(self, name, getattr(self, name), "(min, max, step) with max > min, step > 0")
            cells = (hi - lo) / res
            if abs(cells - round(cells)) > 1e-6:
                _fail(self, name, getattr(self, name),
                      f"a range divisible by its step ({hi} - {lo} is {cells:g} steps)")
        if self.query_en_dim % self.query_en_heads:
            _fail(self, "query_en_heads", self.query_en_heads, f"a divisor of query_en_dim={self.query_en_dim}")
        if self.tf_de_dim % self.tf_de_heads:
            _fail(self, "tf_de_heads", self.tf_de_heads, f"a divisor of tf_de_dim={self.tf_de_dim}")
        if self.bev_encoder_size % 16:
            _fail(self, "bev_encoder_size", self.bev_encoder_size, "a multiple of 16 (the BEV encoder's stride)")
        if self.target_noise_threshold < 0 or self.target_range <= 0:
            _fail(self, "target_range", (self.target_range, self.target_noise_threshold),
                  "target_range > 0 and target_noise_threshold >= 0")

    # Derived sizes ---------------------------------------------------------------------------
    @property
    def bev_shape(self) -> tuple[int, int, int]:
        """Cells of the splat grid along x, y, z."""
        return tuple(int(round((hi - lo) / res)) for lo, hi, res in
                     (self.bev_x_bound, self.bev_y_bound, self.bev_z_bound))

    @property
    def depth_bins(self) -> int:
        lo, hi, step = self.d_bound
        return int(round((hi - lo) / step))

    @property
    def fused_cells(self) -> int:
        """Cells of the fused BEV token map (256 for the defaults: 16×16)."""
        return (self.bev_encoder_size // 16) ** 2

    @property
    def fused_channels(self) -> int:
        return self.bev_encoder_channels[-1]

    @property
    def memory_tokens(self) -> int:
        """Tokens of the trajectory decoder's memory: the fused channels ("channels" layout) or
        cells ("cells"), and with `image_tokens` one more per camera."""
        fused = self.fused_channels if self.memory_layout == "channels" else self.fused_cells
        return fused + (len(CAMERAS) if self.image_tokens else 0)


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedule, loop and checkpoints (docs/design.md §5)."""

    # Epochs over the training split.
    epochs: int = 40
    # Global batch, split over all devices of all processes.
    batch_size: int = 16
    # Peak learning rate.
    learning_rate: float = 1e-4
    # "adam_l2": the reference's Adam with L2 decay added to the gradient; "adamw": decoupled;
    # "sgd": SGD with momentum 0.9 and L2 decay (Adam turns float rounding in near-zero gradients
    # into full-size steps, so comparisons of runs across device layouts use SGD).
    optimizer: Literal["adam_l2", "adamw", "sgd"] = "adam_l2"
    weight_decay: float = 1e-5
    # "cosine_epoch": cosine annealing stepped once per epoch (reference); "cosine_step" per step.
    schedule: Literal["cosine_epoch", "cosine_step", "constant"] = "cosine_epoch"
    # Linear warm-up steps (0: none).
    warmup_steps: int = 0
    # Global-norm gradient clipping (0: none).
    grad_clip_norm: float = 0.0
    # Validate every this many epochs.
    val_every_epochs: int = 5
    # Keep this many best checkpoints by validation loss (plus the latest).
    keep_best: int = 3
    # Save a checkpoint every this many steps as well as at each epoch end (0: epochs only).
    save_every_steps: int = 0
    # Log metrics every this many steps.
    log_every_steps: int = 10
    # Seed of parameters, dropout and the data order.
    seed: int = 16
    # Warm start of a run that has no checkpoint of its own yet (a resumed run ignores it): a
    # run directory (its best checkpoint) or a checkpoint step directory. Each parameter and
    # BatchNorm statistic of this config's network that the checkpoint holds under the same name
    # starts from the checkpoint's value (the same shape, or a clear error), the others from the
    # fresh initialisation; the optimiser starts afresh at step 0. E.g. the planner trained on a
    # camera path pretrained with planning_weight 0 (docs/design.md §5). "": none.
    init_from: str = ""
    # The network's top-level modules whose arrays init_from takes (empty: all), e.g.
    # [lss_bev_model, image_res_encoder] for the camera path alone. A planning_weight-0 run
    # leaves the modules its objective does not reach untrained but not unchanged: the L2 decay
    # shrinks their weights towards 0 (Adam scales its gradient up to a full step).
    init_from_modules: tuple[str, ...] = ()
    # Validation samples scored with free-running greedy decoding (0: all).
    val_greedy_samples: int = 64
    # Soft token labels (docs/design.md §4.7): in training each coordinate target is scored
    # against (1 − mix)·one-hot + mix·(a Gaussian of σ = token_label_sigma bins around it; a bin
    # is 2 cm for x and y with the reference's tokens). σ = 0: the reference's one-hot
    # cross-entropy. Validation's loss is the plain cross-entropy either way.
    token_label_sigma: float = 0.0
    token_label_mix: float = 0.5
    # Input-token noise (docs/design.md §4.7): in training the decoder reads each coordinate
    # token moved by round(σ·N(0, 1)) bins, σ = this, and is scored against the exact targets
    # (0: off, the reference's teacher forcing).
    token_input_noise: float = 0.0
    # Exponential moving average of the parameters (docs/design.md §5): after each step
    # ema <- d·ema + (1 − d)·params with d = min(ema_decay, (1 + step) / (10 + step)), and the
    # average is what the run validates, picks its best checkpoint by and saves as its
    # variables (evaluation, export and fine-tuning read it); the raw parameters travel in the
    # checkpoint's train part. 0: off (the reference's recipe: the last parameters).
    ema_decay: float = 0.0
    # Weight of the planning loss (the token cross-entropy, or the GRU's squared error) in the
    # objective. 0 trains the auxiliary heads below alone (depth, BEV segmentation, heading) and
    # whatever of the network they reach: with the heading head on the camera map, the camera
    # path by itself (a pretraining of it, docs/design.md §5). Such a run keeps its best
    # checkpoints by the validation objective (the weighted auxiliary losses) instead of the
    # planning loss.
    planning_weight: float = 1.0
    # Weight of the BEV segmentation loss added to the token loss (model.bev_seg_head; 0 for
    # the reference's recipe, which has no such head).
    bev_seg_weight: float = 0.0
    # Class weights (free, occupied, target) of that cross-entropy, a weighted mean over cells:
    # free cells are most of the map (80-85% of the default 20 m grid in the simulator's lots),
    # so unweighted the head learns "free" first and the rare classes slowly.
    bev_seg_class_weights: tuple[float, float, float] = (1.0, 2.0, 2.0)
    # Weight of the heading loss (model.heading_head): the squared distance between the head's
    # (cos, sin) and the parked heading's, summed over the two and averaged over the batch.
    heading_weight: float = 0.0
    # Weight of the depth loss (needs model.use_depth_distribution): the cross-entropy of the
    # lift's depth logits against the bin nearest the true depth along each feature cell's ray
    # (the simulator's depth_gt maps), averaged over the cells whose ray meets something within
    # model.d_bound. 0 for the reference's recipe, whose depth distribution learns from the
    # planning loss alone.
    depth_weight: float = 0.0
    # Multi-process runs: the longest one process waits for the others, in seconds (to connect at
    # start-up, in a step's or validation's collectives, at a checkpoint's barriers, to save on
    # SIGTERM; a process's own compiling does not count, the others wait for it at a barrier
    # after); past it the process exits with a line naming the checkpoint to resume from. Keep
    # it above the slowest host's compilation, validation and save (docs/multihost.md).
    barrier_timeout_s: int = 1200
    # Global batches put on the devices ahead of the step that trains on them (the host reads
    # and sends them while a step runs; docs/design.md §6). The host reads the loss only every
    # log_every_steps (and before a checkpoint): a non-finite loss stops the run at most that
    # many steps after it appeared, before anything of it is saved.
    device_prefetch: int = 2

    def __post_init__(self):
        _positive(self, "epochs", "batch_size", "val_every_epochs", "keep_best", "log_every_steps",
                  "barrier_timeout_s", "device_prefetch")
        _nonnegative(self, "warmup_steps", "save_every_steps", "val_greedy_samples")
        if not self.learning_rate > 0:
            _fail(self, "learning_rate", self.learning_rate, "a positive number")
        if self.weight_decay < 0 or self.grad_clip_norm < 0:
            _fail(self, "weight_decay", (self.weight_decay, self.grad_clip_norm), "non-negative numbers")
        _nonnegative(self, "planning_weight", "bev_seg_weight", "heading_weight", "depth_weight",
                     "token_label_sigma", "token_input_noise")
        if not 0 <= self.ema_decay < 1:
            _fail(self, "ema_decay", self.ema_decay, "a number in [0, 1) (0: off)")
        if not 0 < self.token_label_mix <= 1:
            _fail(self, "token_label_mix", self.token_label_mix, "a number in (0, 1]")
        if not all(w > 0 for w in self.bev_seg_class_weights):
            _fail(self, "bev_seg_class_weights", self.bev_seg_class_weights, "three positive weights")


@dataclass(frozen=True)
class SimConfig:
    """The procedural parking world, its car and the expert (docs/design.md §8)."""

    # Camera rig JSON in the reference's camera_config_right_hand.json format ("" = the
    # reference car's rig, docs/design.md §1).
    camera_config: str = ""
    # Rendered image size (width, height); the rig's intrinsics are rescaled to it. A rig whose
    # aspect ratio differs (a 4:3 camera) is rendered at this width and its own aspect ratio.
    render_size: tuple[int, int] = (480, 270)
    # Rig randomisation of the generated tasks (docs/simulator.md; jparking's, off by default):
    # each task's rig is drawn from rig_files (rig JSON files, uniformly; empty: camera_config),
    # then every camera is moved by up to rig_move_m metres in a random direction, turned by up
    # to rig_tilt_deg degrees about a random axis and its field of view changed by up to
    # ±rig_fov_deg degrees. The task's camera_config_right_hand.json holds the rig it was
    # rendered with, so the reader (and the reference's loader) use its true calibration.
    rig_files: tuple[str, ...] = ()
    rig_move_m: float = 0.0
    rig_tilt_deg: float = 0.0
    rig_fov_deg: float = 0.0
    # Scenes to draw tasks from (the paper's A, B, C).
    scenes: tuple[str, ...] = ("A", "B", "C")
    # Generated tasks for the train and val splits when the dataset is synthetic.
    train_tasks: int = 200
    val_tasks: int = 20
    # Seed of the generated dataset (val lots use disjoint seeds).
    seed: int = 0
    # Generator worker processes.
    workers: int = 2
    # Car: wheelbase, footprint, rear overhang (rear axle to rear bumper), in metres.
    wheelbase: float = 2.75
    length: float = 4.7
    width: float = 1.9
    rear_overhang: float = 1.0
    # Steering limit (deg), steering-rate limit (deg/s), first-order steering lag (s).
    max_steer_deg: float = 35.0
    max_steer_rate_deg: float = 60.0
    steer_lag_s: float = 0.1
    # Acceleration and braking limits (m/s^2).
    max_accel: float = 1.5
    max_brake: float = 3.0
    # Integration step of the car (s).
    dt: float = 0.05
    # Expert: turning radii are drawn from [min_radius_scale, max_radius_scale] × the car's
    # minimum radius; arc-length sampling step of the path (m) and frames per second of a task.
    min_radius_scale: float = 1.05
    max_radius_scale: float = 1.6
    # The generator's expert first tries a radius (from the range above) and a final straight
    # (1.0-2.8 m) drawn at random and adds a small lateral wobble: the spread of a human driver,
    # so that one start has many right answers. false: it plans as the closed-loop oracle does,
    # the first candidate of the fixed order alone (jparking's; docs/simulator.md): one start,
    # one path, the same rules the closed-loop round's labels follow.
    expert_variation: bool = True
    # The generator's expert plans for the car with the steering limit 3 degrees short of its own
    # (`sim.expert.EXPERT_STEER_RESERVE_DEG`), as the closed-loop oracle and the evaluation's expert
    # do (jparking's; docs/simulator.md). false: at the car's own limit, where the shortest
    # candidate, and so the path taken, turns at full lock (in 50 of the 60 tasks the quickstart
    # generates without this), with no steering left to correct an error with.
    expert_steer_reserve: bool = False
    path_step: float = 0.1
    expert_speed: float = 1.0
    # Room the expert leaves on its approach (jparking's; empty: the plain 10 cm margin on the
    # whole path, the earlier datasets bit for bit): clearances in metres, largest first, that
    # the part of a maneuver before its final straight into the slot should keep from every
    # obstacle. Final straights of 3.0 and 3.5 m join the candidates; of them, in their usual
    # order, the expert takes the first that keeps the largest of these clearances, else the
    # first that keeps the next, and settles for the plain margin when none does. The oracle of
    # closed-loop learning plans the same way. A learned planner imitates these paths: room
    # beside the neighbour's corner is room for its own errors.
    expert_clearance: tuple[float, ...] = ()
    record_hz: float = 10.0
    # Keep only tasks whose yaw change (last frame's yaw minus the first's, degrees, as the
    # reference computes it) lies strictly inside (min, max). (60, 120): the tasks the
    # reference's loader reads (it raises on others); its data toolkit keeps 50-135.
    yaw_change_deg: tuple[float, float] = (60.0, 120.0)
    # Fraction of generated tasks that are recovery tasks (jparking's, not the reference's):
    # the expert starts part-way along one of its own maneuvers, displaced sideways by up to
    # recovery_offset_m and turned by up to recovery_yaw_deg, and plans back into the slot, so
    # that the data shows how to correct the drift a learned planner has in closed loop.
    recovery_fraction: float = 0.0
    recovery_offset_m: float = 0.5
    recovery_yaw_deg: float = 15.0
    # Clutter that only the cameras can reveal (jparking's; 0 keeps the paper's scenes, and
    # the same lots, bit for bit): the probability that a car in a neighbour slot of the
    # target is parked over the line (moved up to 0.35 m towards the target, up to 1.2 m out
    # into the aisle, turned up to 6°), and the probability that a B or C lot has an obstacle
    # (a crate, a cone cluster) standing in the aisle in front of a slot next to the target. The
    # expert plans around both; a planner that does not look cannot.
    misparked_prob: float = 0.0
    aisle_obstacle_prob: float = 0.0
    # Slot rows that lean (jparking's; 0 keeps the paper's perpendicular slots, and the same
    # lots, bit for bit): each lot's rows are turned from perpendicular to the aisle by an angle
    # drawn uniformly within ±this many degrees (both rows mirror each other, as on a one-way
    # aisle). The target point alone then no longer fixes the parked heading: the slot's lines
    # and its neighbours, which only the cameras show, do.
    slot_lean_deg: float = 0.0
    # Write each frame's ground-truth bird's-eye map (bev_gt/NNNN.png: free, occupied, target
    # slot on the model's BEV grid) into the task folder, for model.bev_seg_head; the
    # reference's loader ignores it.
    write_bev_gt: bool = True
    # Write each frame's depth maps (depth_gt/NNNN.png: the four cameras' per-pixel depth along
    # the optical axis, millimetres, stacked) into the task folder, for train.depth_weight; the
    # reference's loader ignores it.
    write_depth_gt: bool = True

    def __post_init__(self):
        bad = [s for s in self.scenes if s not in ("A", "B", "C")]
        if bad or not self.scenes:
            _fail(self, "scenes", self.scenes, "a non-empty subset of A, B, C")
        _positive(self, "train_tasks", "workers")
        _nonnegative(self, "val_tasks")
        for name in ("wheelbase", "length", "width", "max_steer_deg", "max_steer_rate_deg",
                     "max_accel", "max_brake", "dt", "path_step", "expert_speed", "record_hz"):
            if not getattr(self, name) > 0:
                _fail(self, name, getattr(self, name), "a positive number")
        lo, hi = self.yaw_change_deg
        if not 0.0 <= lo < hi <= 180.0:
            _fail(self, "yaw_change_deg", self.yaw_change_deg, "(min, max) degrees with 0 <= min < max <= 180")
        for name in ("recovery_fraction", "misparked_prob", "aisle_obstacle_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                _fail(self, name, getattr(self, name), "a fraction in [0, 1]")
        _nonnegative(self, "recovery_offset_m", "recovery_yaw_deg", "rig_move_m", "rig_tilt_deg", "rig_fov_deg")
        if not 0.0 <= self.slot_lean_deg <= 30.0:
            _fail(self, "slot_lean_deg", self.slot_lean_deg, "degrees in [0, 30]")
        if self.rig_tilt_deg > 90.0 or self.rig_fov_deg >= 90.0:
            _fail(self, "rig_tilt_deg", (self.rig_tilt_deg, self.rig_fov_deg),
                  "rig_tilt_deg at most 90 and rig_fov_deg below 90 degrees")
        c = self.expert_clearance
        if any(not 0.0 < v <= 2.0 for v in c) or any(a <= b for a, b in zip(c, c[1:])):
            _fail(self, "expert_clearance", c, "clearances in metres in (0, 2], largest first, each smaller than the one before")
        if not 1.0 <= self.min_radius_scale <= self.max_radius_scale:
            _fail(self, "min_radius_scale", self.min_radius_scale, "1 <= min_radius_scale <= max_radius_scale")
        if self.dt > 0.05:
            _fail(self, "dt", self.dt, "at most 0.05 s")


@dataclass(frozen=True)
class EvalConfig:
    """Controller and closed-loop episodes (docs/design.md §7–8)."""

    # Closed-loop episodes and their seed (held-out worlds, disjoint from training seeds).
    episodes: int = 30
    seed: int = 1_000_000
    # Re-plan frequency (reference `trajectory_pub_frequency`, Hz).
    trajectory_pub_frequency: float = 1.0
    # Reverse speed target (m/s).
    target_speed: float = 1.0
    # Episode time-out (s).
    timeout_s: float = 60.0
    # Success: stopped inside the slot with slot-frame errors within these bounds, held this long.
    max_lateral_error: float = 0.6
    max_longitudinal_error: float = 1.0
    max_yaw_error_deg: float = 10.0
    hold_s: float = 1.0
    # Rear-wheel-feedback gains on heading error and lateral error.
    rwf_k_heading: float = 2.0
    rwf_k_lateral: float = 1.0
    # Cascade PID: speed loop (throttle/brake) and steering loop (steering rate).
    speed_kp: float = 1.5
    speed_ki: float = 0.2
    speed_kd: float = 0.0
    steer_kp: float = 8.0
    steer_ki: float = 0.0
    steer_kd: float = 0.0
    # Episodes run in parallel processes.
    workers: int = 2
    # The model planner ends each plan where it passes closest to the target point (the point
    # the network is given), so that the car never reverses past the target: the network's
    # path gives the shape, the target the stop. Without it the car stops wherever the latest
    # plan's noisy end lies, and since it only reverses, those ends ratchet it ever deeper.
    clip_plan_at_target: bool = True
    # Bend each model plan so that it ends on the target point (after the clip above, that moves
    # the end sideways onto it), adding at most this share of the car's tightest curvature
    # (tan(max_steer) / wheelbase); 0 = the network's path as it is (the reference).
    bend_plan_to_target: float = 0.0
    # How the controller drives the model's plan: "reverse" throughout (the reference's plans
    # are reversing segments), or "path": forward or in reverse as the path's first step leaves
    # the car, turning back at every cusp of the de-tokenized points (a plan that pulls forward
    # before it reverses in; docs/dagger.md "Pulling forward").
    plan_directions: str = "reverse"
    # The rig the model planner is told (camera_config_right_hand.json; "" = the rig rendered,
    # sim.camera_config): a different file evaluates a car whose cameras moved after they were
    # calibrated (evaluate.py --calibration).
    calibration: str = ""
    # Plan each re-plan twice, from the view as it is and from its mirror image (the images
    # flipped left-right, left and right cameras swapped, the rig and the target mirrored across
    # the car's axis), and drive the mean of the plan and the mirror plan's mirror image
    # (docs/design.md §7): a bias of the network towards one side cancels. Twice the network
    # calls per re-plan.
    mirror_average: bool = False
    # Decode each plan's tokens by beam search with this many beams (1: greedy, the reference):
    # the plan returned is the beam of highest summed token log-probability divided by its
    # length^beam_length_alpha (docs/design.md §4.8).
    beam_width: int = 1
    beam_length_alpha: float = 1.0

    def __post_init__(self):
        _positive(self, "episodes", "trajectory_pub_frequency", "target_speed", "timeout_s", "workers", "beam_width")
        _nonnegative(self, "bend_plan_to_target", "beam_length_alpha")
        _in(self, "plan_directions", ("reverse", "path"))


@dataclass(frozen=True)
class DaggerConfig:
    """Closed-loop learning (`python -m jparking.train.dagger`): rounds of roll out -> label
    with the oracle -> aggregate -> fine-tune -> evaluate (docs/dagger.md)."""

    # Rounds after the base training (round 0 is the plain training run).
    rounds: int = 2
    # Closed-loop roll-outs per round, on training-split worlds (lots disjoint from every
    # validation and evaluation lot by construction), their seed (round k uses seed + k).
    rollout_episodes: int = 30
    seed: int = 3_000_000
    # Visited states labelled per roll-out: spread evenly over its re-plans after the start, the
    # last one included (where a failing episode went wrong); a state the oracle cannot plan
    # from gives way to the next re-plan, latest first (docs/dagger.md).
    states_per_episode: int = 3
    # The same for a roll-out that did not park (a collision, a stop outside or askew, a
    # time-out): where the policy went wrong there is more to label. 0: states_per_episode.
    states_per_failed_episode: int = 0
    # A state whose oracle maneuver is shorter than this (m) is not written (nothing to learn:
    # the car is parked, or nearly).
    min_maneuver_m: float = 1.0
    # Where no reverse-in maneuver reaches the parked pose (askew in the slot's mouth, mostly),
    # the oracle may aim at the nearest parked pose moved across the slot by up to
    # oracle_lateral_m and turned by up to oracle_yaw_deg (steps of half these; docs/dagger.md),
    # inside the success tolerance of `eval`. 0 and 0: the exact parked pose only.
    oracle_lateral_m: float = 0.0
    oracle_yaw_deg: float = 0.0
    # Where no reverse-in maneuver exists from the visited pose (nor to a goal within that
    # room), the oracle may first drive forward, straight or on its tightest arc either way, up
    # to this far (legs of 0.5 m steps, the shortest that works), and reverse in from there
    # (docs/dagger.md "Pulling forward"). 0: reverse only. Needs eval.plan_directions: path.
    oracle_pullout_m: float = 0.0
    # beta-mixing: the probability that a re-plan of a roll-out is the oracle's instead of the
    # policy's (beta·beta_decay^(k-1) in round k >= 1); 0 is pure DAgger on the policy's own states.
    beta: float = 0.0
    beta_decay: float = 0.5
    # Fine-tuning per round: epochs over the aggregate of all rounds, warm-started from the
    # previous round's best checkpoint with a fresh optimiser, at this multiple of
    # train.learning_rate.
    epochs_per_round: int = 2
    lr_scale: float = 0.5
    # What stands for round k >= 1 (its roll-outs' policy in round k+1, the next round's start,
    # its evaluation): its fine-tuned variables θ_k interpolated with its start's θ_{k-1},
    # (1 − a)·θ_{k-1} + a·θ_k with a = this, written to round_<k>/interpolated_<a>/
    # (docs/dagger.md "Interpolating a round with its start"). 1: the fine-tuned variables.
    interpolate: float = 1.0
    # Closed-loop episodes evaluated after each round, on validation-split worlds (never the
    # evaluation seeds of `evaluate.py`), and their seed.
    eval_episodes: int = 30
    eval_seed: int = 4_000_000
    # The round that stands for the run where one is evaluated (the quickstart, train.replicate):
    # "best", the most parking on those validation worlds (a tie to the later round); "last",
    # the last round (docs/dagger.md, "Which round stands for the run").
    choose: Literal["best", "last"] = "best"

    def __post_init__(self):
        _positive(self, "rollout_episodes", "states_per_episode", "epochs_per_round", "lr_scale",
                  "eval_episodes")
        _nonnegative(self, "rounds", "states_per_failed_episode", "min_maneuver_m", "oracle_lateral_m",
                     "oracle_yaw_deg", "oracle_pullout_m")
        _in(self, "choose", ("best", "last"))
        if not 0.0 < self.interpolate <= 1.0:
            _fail(self, "interpolate", self.interpolate, "a fraction in (0, 1] (1: the fine-tuned variables)")
        for name in ("beta", "beta_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                _fail(self, name, getattr(self, name), "a fraction in [0, 1]")


@dataclass(frozen=True)
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)

    def __post_init__(self):
        h, w = self.data.image_size
        stride = 16  # the backbone's deepest stride
        if h % stride or w % stride:
            raise ConfigError(f"data.image_size = {list(self.data.image_size)}: expected both sides "
                              f"divisible by the backbone stride {stride}")
        if self.model.bev_down_sample != 8:
            raise ConfigError(f"model.bev_down_sample = {self.model.bev_down_sample}: expected 8 "
                              "(the camera head's output stride)")
        m = self.model
        if m.bev_seg_head != (self.train.bev_seg_weight > 0):
            raise ConfigError(f"model.bev_seg_head = {str(m.bev_seg_head).lower()} with train.bev_seg_weight = "
                              f"{self.train.bev_seg_weight}: expected both on (weight > 0) or both off "
                              "(the head is trained by that loss alone)")
        if self.train.depth_weight > 0 and not m.use_depth_distribution:
            raise ConfigError(f"train.depth_weight = {self.train.depth_weight} with model.use_depth_distribution = "
                              "false: the depth loss supervises the depth distribution; turn it on or set "
                              "the weight to 0")
        if m.heading_head != (self.train.heading_weight > 0):
            raise ConfigError(f"model.heading_head = {str(m.heading_head).lower()} with train.heading_weight = "
                              f"{self.train.heading_weight}: expected both on (weight > 0) or both off "
                              "(the head is trained by that loss alone)")
        t = self.train
        if t.planning_weight == 0 and not (t.bev_seg_weight > 0 or t.depth_weight > 0 or t.heading_weight > 0):
            raise ConfigError("train.planning_weight = 0 with no auxiliary loss (train.depth_weight, "
                              "bev_seg_weight and heading_weight all 0): nothing would be trained; give one "
                              "of them a weight > 0")
        if m.fusion_method == "query" and m.query_en_dim != m.fused_channels:
            raise ConfigError(f"model.query_en_dim = {m.query_en_dim}: expected the fused channels "
                              f"bev_encoder_channels[-1] = {m.fused_channels}")
        # The trajectory decoder's memory features are the fused cells (reference layout) or the
        # fused channels (cell-token layout); either must equal its width.
        need = m.fused_cells if m.memory_layout == "channels" else m.fused_channels
        if m.image_tokens and (m.decoder_method != "transformer" or m.memory_layout != "cells"):
            raise ConfigError(f"model.image_tokens = true needs the transformer decoder with memory_layout 'cells' "
                              f"(tokens of tf_de_dim features); got decoder_method '{m.decoder_method}', "
                              f"memory_layout '{m.memory_layout}'")
        if m.decoder_method == "transformer" and m.tf_de_dim != need:
            what = ("(bev_encoder_size/16)^2 fused cells" if m.memory_layout == "channels"
                    else "bev_encoder_channels[-1] fused channels")
            raise ConfigError(f"model.tf_de_dim = {m.tf_de_dim}: expected {need}, the {what} of "
                              f"memory_layout '{m.memory_layout}'")

        if self.data.mirror_prob > 0 and m.bev_y_bound[0] != -m.bev_y_bound[1]:
            raise ConfigError(f"data.mirror_prob = {self.data.mirror_prob} with model.bev_y_bound = "
                              f"{list(m.bev_y_bound)}: a mirrored sample's BEV labels need a grid symmetric "
                              "about the car's axis (bounds [-y, y])")

        d, e = self.dagger, self.eval
        if d.oracle_yaw_deg >= e.max_yaw_error_deg:
            raise ConfigError(f"dagger.oracle_yaw_deg = {d.oracle_yaw_deg}: expected less than "
                              f"eval.max_yaw_error_deg = {e.max_yaw_error_deg} (the oracle's goals must park)")
        if d.oracle_pullout_m > 0 and e.plan_directions != "path":
            raise ConfigError(f"dagger.oracle_pullout_m = {d.oracle_pullout_m} with eval.plan_directions = "
                              f"'{e.plan_directions}': expected eval.plan_directions = 'path' (a policy taught "
                              "to pull forward would otherwise have its forward legs driven in reverse)")
        # the footprint centre moves by the rear axle's offset plus the turn's lever arm
        reach = d.oracle_lateral_m + (self.sim.length / 2 - self.sim.rear_overhang) * math.sin(
            math.radians(d.oracle_yaw_deg))
        if reach >= e.max_lateral_error:
            raise ConfigError(f"dagger.oracle_lateral_m = {d.oracle_lateral_m} with oracle_yaw_deg = "
                              f"{d.oracle_yaw_deg}: the goal's footprint centre moves up to {reach:.2f} m "
                              f"across the slot; expected less than eval.max_lateral_error = {e.max_lateral_error}")

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    def replace(self, **sections) -> "Config":
        return dataclasses.replace(self, **sections)


SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "sim": SimConfig,
            "eval": EvalConfig, "dagger": DaggerConfig}

# Keys of earlier versions: (section, old key) -> (new key, old value -> new value). A file or
# override that sets the old key loads as if it set the new one, with a warning; setting both
# is an error.
RENAMED_KEYS: dict[tuple[str, str], tuple[str, dict[Any, Any]]] = {
    # depthwise_impl chose the depthwise convolution's form alone ("conv": XLA's grouped
    # convolution, "shifted": the shifted-slice sum); kernels chooses every convolution and
    # BatchNorm kernel the same way.
    ("model", "depthwise_impl"): ("kernels", {"auto": "auto", "conv": "xla", "shifted": "cpu"}),
}


# ----------------------------------------------------------------------------------------------
# The reference's flat training_real.yaml
# ----------------------------------------------------------------------------------------------

# reference key -> (section, field) of the jparking config it sets. The keys are those of the
# reference's own config/training_real.yaml, plus those of its CARLA sibling (E2E-Carla), whose
# files differ in a few names.
REFERENCE_KEYS: dict[str, tuple[str, str]] = {
    "data_dir": ("data", "data_dir"),
    "training_dir": ("data", "train_split"),
    "validation_dir": ("data", "val_split"),
    "traj_downsample_stride": ("data", "traj_downsample_stride"),
    "autoregressive_points": ("data", "num_points"),
    "item_number": ("data", "item_number"),
    "token_nums": ("data", "token_nums"),
    "append_token": ("data", "append_token"),
    "xy_max": ("data", "xy_max"),
    "num_workers": ("data", "num_workers"),
    "backbone": ("model", "backbone"),
    "bev_encoder_in_channel": ("model", "bev_channels"),
    "bev_x_bound": ("model", "bev_x_bound"),
    "bev_y_bound": ("model", "bev_y_bound"),
    "bev_z_bound": ("model", "bev_z_bound"),
    "d_bound": ("model", "d_bound"),
    "bev_down_sample": ("model", "bev_down_sample"),
    "use_depth_distribution": ("model", "use_depth_distribution"),
    "target_range": ("model", "target_range"),
    "add_noise_to_target": ("model", "add_noise_to_target"),
    "target_noise_threshold": ("model", "target_noise_threshold"),
    "fusion_method": ("model", "fusion_method"),
    "decoder_method": ("model", "decoder_method"),
    "query_en_dim": ("model", "query_en_dim"),
    "query_en_heads": ("model", "query_en_heads"),
    "query_en_layers": ("model", "query_en_layers"),
    "query_en_dropout": ("model", "query_en_dropout"),
    "tf_de_dim": ("model", "tf_de_dim"),
    "tf_de_heads": ("model", "tf_de_heads"),
    "tf_de_layers": ("model", "tf_de_layers"),
    "tf_de_dropout": ("model", "tf_de_dropout"),
    "epochs": ("train", "epochs"),
    "batch_size": ("train", "batch_size"),
    "learning_rate": ("train", "learning_rate"),
    "weight_decay": ("train", "weight_decay"),
    "check_val_every_n_epoch": ("train", "val_every_epochs"),
    "log_every_n_steps": ("train", "log_every_steps"),
    "seed": ("train", "seed"),
    "trajectory_pub_frequency": ("eval", "trajectory_pub_frequency"),
}

# Keys jparking derives from other fields; the file's value is checked against what it derives
# (see from_reference_dict): `process_dim` is the input size [width, height] (jparking's
# data.image_size is (H, W)), `final_dim` the same size as [height, width], `query_en_bev_length`
# the fused BEV cells, `use_fuzzy_target` must be false (jparking has no fuzzy target).
REFERENCE_DERIVED = ("process_dim", "final_dim", "query_en_bev_length", "use_fuzzy_target")

# Keys that name devices, loggers and run paths of the reference's Lightning trainer, or things
# of its CARLA sibling jparking does not have: accepted, and a warning names the ones a file
# sets (jparking picks its devices itself and writes its logs and checkpoints in --workdir).
REFERENCE_IGNORED = {
    "data_mode", "num_gpus", "cuda_device_index", "log_root_dir", "checkpoint_root_dir",
    "resume_path",
    "log_dir", "checkpoint_dir", "log_every_n_steps_val", "training_map", "validation_map",
    "future_frame_nums", "hist_frame_nums", "image_crop", "seg_classes",
    "seg_vehicle_weights", "tf_en_dim", "tf_en_heads", "tf_en_layers",
    "tf_en_dropout", "tf_en_bev_length", "tf_en_motion_length", "tf_de_tgt_dim",
    "tf_de_motion_length", "bev_encoder_out_channel",
}


def from_reference_dict(flat: dict[str, Any], source: str = "<dict>") -> Config:
    """Map the reference's flat config keys onto jparking's sections.

    Derived keys (`REFERENCE_DERIVED`) must agree with what jparking derives; ignored keys
    (`REFERENCE_IGNORED`) are accepted with a warning naming them; any other key is an error.
    """
    sections: dict[str, dict[str, Any]] = {name: {} for name in SECTIONS}
    ignored = []
    for key, value in flat.items():
        if key in REFERENCE_KEYS:
            section, name = REFERENCE_KEYS[key]
            sections[section][name] = value
        elif key in REFERENCE_IGNORED:
            ignored.append(key)
        elif key not in REFERENCE_DERIVED:
            raise ConfigError(f"{source}: unknown reference key '{key}' (value {value!r}); expected "
                              f"one of {sorted([*REFERENCE_KEYS, *REFERENCE_DERIVED, *REFERENCE_IGNORED])}")
    if "process_dim" in flat:
        sections["data"]["image_size"] = _reference_size(flat["process_dim"], "process_dim", "[width, height]",
                                                         source)[::-1]
    if flat.get("use_fuzzy_target", False) is not False:
        raise ConfigError(f"{source}: use_fuzzy_target = {flat['use_fuzzy_target']!r}: expected false "
                          "(jparking conditions on the precise target point only)")
    cfg = from_dict(sections, source)
    if "final_dim" in flat:
        final = _reference_size(flat["final_dim"], "final_dim", "[height, width]", source)
        if final != list(cfg.data.image_size):
            raise ConfigError(f"{source}: final_dim = {flat['final_dim']!r}: expected the input size "
                              f"[height, width] = {list(cfg.data.image_size)} (process_dim is [width, height])")
    if "query_en_bev_length" in flat and flat["query_en_bev_length"] != cfg.model.fused_cells:
        raise ConfigError(f"{source}: query_en_bev_length = {flat['query_en_bev_length']!r}: expected "
                          f"{cfg.model.fused_cells}, the fused BEV cells (bev_encoder_size/16)^2")
    if ignored:
        log.warning("%s: ignoring reference key(s) %s (devices, loggers and run paths: jparking picks "
                    "its devices itself and writes logs and checkpoints in --workdir)", source, ", ".join(ignored))
    return cfg


def _reference_size(value: Any, key: str, order: str, source: str) -> list[int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{source}: {key} = {value!r}: expected two integers {order}")
    return list(value)


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def from_dict(raw: dict[str, Any], source: str = "<dict>") -> Config:
    """Build a Config from a nested dict (section -> field -> value) over the defaults."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a mapping of sections, got {type(raw).__name__}")
    unknown = set(raw) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {sorted(unknown)}; expected {sorted(SECTIONS)}")
    built = {}
    for name, cls in SECTIONS.items():
        values = raw.get(name) or {}
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section '{name}' must be a mapping, got {values!r}")
        built[name] = _build(cls, _renamed(name, values, f"{source}: {name}"), f"{source}: {name}")
    try:
        return Config(**built)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a YAML config (ours, or the reference's flat one) and apply `key=value` overrides.

    Overrides use dotted names (`train.batch_size=4`); values are parsed as YAML.
    """
    raw: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: invalid YAML: {e}") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
    # The reference's file is flat: no section names and no nested mappings.
    flat = bool(raw) and not (set(raw) & set(SECTIONS)) and not any(isinstance(v, dict) for v in raw.values())
    if flat:
        base = from_reference_dict(raw, source).to_dict()
    else:
        base = {k: dict(v or {}) if isinstance(v, dict) else v for k, v in raw.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected section.key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) != 2:
            raise ConfigError(f"override '{item}': expected section.key=value, e.g. train.batch_size=4")
        section, name = parts
        if section not in SECTIONS:
            raise ConfigError(f"override '{item}': unknown section '{section}'; expected {sorted(SECTIONS)}")
        base.setdefault(section, {})
        if not isinstance(base[section], dict):
            raise ConfigError(f"{source}: section '{section}' must be a mapping")
        base[section][name] = yaml.safe_load(value)
    return from_dict(base, source if not overrides else f"{source} (+ overrides)")


def command_config(ap, path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """A command's start: its log lines set up (INFO with time and logger; absl's at WARNING, as
    orbax logs every save step at INFO), then `load_config(path, overrides)`, a bad file or value
    ending the command as an error of its argparse parser `ap` (usage, and the message naming
    the field and what was expected)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    try:
        return load_config(path, overrides)
    except ConfigError as e:
        ap.error(str(e))


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


# ----------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------


def _renamed(section: str, values: dict[str, Any], where: str) -> dict[str, Any]:
    """`values` of `section` with its renamed keys (`RENAMED_KEYS`) under their new names."""
    out = dict(values)
    for (sec, old), (new, mapping) in RENAMED_KEYS.items():
        if sec != section or old not in out:
            continue
        value = out.pop(old)
        if new in out:
            raise ConfigError(f"{where}.{old} = {value!r} and {new} = {out[new]!r}: expected {new} "
                              f"alone ({old} is its old name)")
        if value not in list(mapping):  # (a list would not hash)
            raise ConfigError(f"{where}.{old} = {value!r}: expected one of {list(mapping)} "
                              f"({old} is now {new}: {', '.join(f'{a} -> {b}' for a, b in mapping.items())})")
        out[new] = mapping[value]
        log.warning("%s.%s = %s is deprecated: read as %s = %s (set %s instead)", where, old, value, new,
                    mapping[value], new)
    return out


def _build(cls, values: dict[str, Any], where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; expected some of {sorted(names)}")
    converted = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in values.items()}
    try:
        return cls(**converted)
    except ConfigError as e:
        raise ConfigError(f"{where}.{e}") from None


def _coerce(value: Any, hint: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key} = {value!r}: expected one of {list(args)}")
        return value
    if origin in (types.UnionType, typing.Union):
        for arg in args:
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                pass
        raise ConfigError(f"{key} = {value!r}: expected {hint}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{key} = {value!r}: expected a list of {len(args)} values")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: expected a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: expected a string")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")


def _fail(obj, name: str, value: Any, expected: str):
    raise ConfigError(f"{name} = {value!r}: expected {expected}")


def _positive(obj, *names: str):
    for name in names:
        if not getattr(obj, name) > 0:
            _fail(obj, name, getattr(obj, name), "a positive value")


def _nonnegative(obj, *names: str):
    for name in names:
        if getattr(obj, name) < 0:
            _fail(obj, name, getattr(obj, name), "a non-negative value")


def _in(obj, name: str, allowed: tuple):
    if getattr(obj, name) not in allowed:
        _fail(obj, name, getattr(obj, name), f"one of {list(allowed)}")


def _to_plain(x):
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_plain(v) for v in x]
    return x
