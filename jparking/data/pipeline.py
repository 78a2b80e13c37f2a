"""The grain input pipeline: samples -> shuffle(seed) -> decode in workers -> batch -> prefetch.

```
MapDataset.source(samples)
  .shuffle(seed)                      # a new permutation every epoch (seed folded with it)
  .slice(: steps_per_epoch·B)         # whole global batches per epoch, no straddling
  .repeat(epochs)
  .map(DecodeSample)                  # PNG -> nearest resize (OpenCV), uint8
                                      # (with data.mirror_prob or data.color_jitter:
                                      #  DecodeAugmented, by position)
  .batch(B / process_count)           # this process's share of a global batch ...
  [process_index :: process_count]    # ... global batch g = local batches g·P .. g·P+P-1
  .to_iter_dataset(ReadOptions(read_threads, prefetch_buffer)).mp_prefetch(workers)
```

Every batch is a dict of numpy arrays with fixed shapes:
images (b, 4, H, W, 3) uint8 RGB (the model normalises them on the device), intrinsics (b, 4, 3, 3),
extrinsics (b, 4, 4, 4), target (b, 2),
tokens (b, T) int32, points (b, P, 2) float32, num_points (b,) int32, index (b,) int32 (the
sample's position in its split), target_yaw (b,) float32 (the parked heading in the ego frame);
and bev_gt (b, X, Y) int32 (the frame's true BEV labels) when the samples were read with a BEV grid,
depth_gt (b, 4, h, w) float32 (the true depth in metres along each feature cell's ray, 0: none)
when they were read with a depth downsample (reader.py).
The iterator's `get_state()`/`set_state()` is what the trainer checkpoints, so a resumed run
sees exactly the batches it would have seen.

With `data.mirror_prob` > 0 each training sample is, with that probability, seen mirrored across
the car's axis (`mirror_arrays`); whether it is depends on the seed and its position in the run's
order alone, so a resumed run mirrors the same samples, and a sample is drawn anew every epoch.
With `data.color_jitter` = j > 0 each camera image of a training sample has its brightness,
contrast and saturation scaled by factors drawn uniformly from [1 − j, 1 + j] (`jitter_colors`),
drawn the same way (by seed and position) from a stream of their own.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import grain
import numpy as np

from jparking.config import ConfigError, DataConfig
from jparking.data.reader import DatasetError, Sample
from jparking.data.transforms import resize_images
from jparking.geometry import MIRRORED_CAMERAS, mirror_rig
from jparking.tokens import tokenize
from jparking.sim.bev_map import NUM_CLASSES


class DecodeSample(grain.transforms.Map):
    """Sample -> dict of arrays, decoding the four PNGs (runs in the worker processes)."""

    def __init__(self, cfg: DataConfig):
        self.cfg = cfg
        cv2.setNumThreads(1)  # one decode per worker process; no oversubscription of cores

    def map(self, s: Sample) -> dict[str, np.ndarray]:
        imgs = []
        for path in s.image_paths:
            bgr = cv2.imread(path, cv2.IMREAD_COLOR)
            if bgr is None:
                raise DatasetError(f"{path}: cannot decode PNG (sample {s.name})")
            imgs.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        out = decoded_arrays(s, resize_images(imgs, self.cfg))
        if s.bev_gt_path:
            out["bev_gt"] = read_bev_gt(s.bev_gt_path, s.name)
        if s.depth_gt_path:
            out["depth_gt"] = read_depth_gt(s.depth_gt_path, s.name)[s.depth_gt_index]
        return out


# stream of the mirror draws, apart from every other use of the seed
MIRROR_STREAM = 0x6D6972


def mirror_arrays(a: dict[str, np.ndarray], s: Sample, cfg: DataConfig) -> dict[str, np.ndarray]:
    """Sample `s`'s decoded arrays `a` as the mirrored world (y -> −y) would show them: each
    camera's image flipped left-right and left and right swapped (`geometry.MIRRORED_CAMERAS`),
    the rig as `geometry.mirror_rig` mirrors it, the target's y and heading negated, the
    waypoints' y negated and re-tokenised, the progress tokens of the negated progress (a left
    task is a right one mirrored), depth labels flipped with their cameras, BEV labels flipped
    across the grid's y axis (symmetric about the car's axis: checked by the config)."""
    cams = list(MIRRORED_CAMERAS)
    out = dict(a)
    out["images"] = np.ascontiguousarray(a["images"][cams, :, ::-1])
    k, e = mirror_rig(a["intrinsics"], a["extrinsics"], cfg.image_size[1])
    out["intrinsics"], out["extrinsics"] = k.astype(np.float32), e.astype(np.float32)
    flip = np.array([1.0, -1.0], np.float32)
    out["target"] = a["target"] * flip
    out["target_yaw"] = np.float32(-a["target_yaw"])
    out["points"] = a["points"] * flip
    n, m = int(a["num_points"]), cfg.item_number
    seq = a["tokens"].copy()  # [BOS, x1, y1, (p1,) x2, ...]: item i of waypoint j at 1 + m·j + i
    seq[2:1 + m * n:m] = tokenize(out["points"][:n, 1], cfg.token_nums, cfg.xy_max)
    if m == 3:
        seq[3:1 + m * n:m] = tokenize(-s.progress[:n], cfg.token_nums, 1.0)
    out["tokens"] = seq
    if "depth_gt" in a:
        out["depth_gt"] = np.ascontiguousarray(a["depth_gt"][cams, :, ::-1])
    if "bev_gt" in a:
        out["bev_gt"] = np.ascontiguousarray(a["bev_gt"][:, ::-1])
    return out


# stream of the colour-jitter draws, apart from the mirror draws
COLOR_STREAM = 0x636F6C


def color_factors(rng: np.random.Generator, cameras: int, strength: float) -> np.ndarray:
    """(cameras, 3) float32 factors (brightness, contrast, saturation), each uniform in
    [1 − strength, 1 + strength]."""
    return rng.uniform(1.0 - strength, 1.0 + strength, (cameras, 3)).astype(np.float32)


# ITU-R BT.601 luma weights of R, G, B: the grey a saturation factor blends towards
LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def jitter_colors(images: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB images and (N, 3) factors (brightness b, contrast c, saturation s)
    -> uint8, per image in this order: v·b; about the image's mean grey level m, m + (v − m)·c;
    about each pixel's grey level g = LUMA·rgb, g + (v − g)·s; rounded and clipped to 0..255.
    Colours only: every pixel keeps its place, so the rig and every label still hold."""
    x = images.astype(np.float32)
    b, c, s = (factors[:, i, None, None, None] for i in range(3))
    x = x * b
    mean = (x @ LUMA).mean(axis=(1, 2))[:, None, None, None]
    x = mean + (x - mean) * c
    grey = (x @ LUMA)[..., None]
    x = grey + (x - grey) * s
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


class DecodeAugmented(grain.transforms.MapWithIndex):
    """`DecodeSample`, then `mirror_arrays` with probability `data.mirror_prob` and
    `jitter_colors` with strength `data.color_jitter`, each drawn from (seed, its stream, the
    sample's position in the run's order)."""

    def __init__(self, cfg: DataConfig, seed: int):
        self.decode, self.cfg, self.seed = DecodeSample(cfg), cfg, int(seed)

    def map_with_index(self, index: int, s: Sample) -> dict[str, np.ndarray]:
        out = self.decode.map(s)
        if self.cfg.mirror_prob > 0 and \
                np.random.default_rng([self.seed, MIRROR_STREAM, int(index)]).random() < self.cfg.mirror_prob:
            out = mirror_arrays(out, s, self.cfg)
        if self.cfg.color_jitter > 0:
            rng = np.random.default_rng([self.seed, COLOR_STREAM, int(index)])
            out["images"] = jitter_colors(out["images"], color_factors(rng, len(out["images"]), self.cfg.color_jitter))
        return out


def read_depth_gt(path: str, name: str) -> np.ndarray:
    """A depth_gt PNG (uint16 millimetres) -> flat float32 metres."""
    mm = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if mm is None or mm.ndim != 2 or mm.dtype != np.uint16:
        raise DatasetError(f"{path}: cannot decode a single-channel 16-bit depth map (sample {name})")
    return mm.ravel().astype(np.float32) / np.float32(1000.0)


def read_bev_gt(path: str, name: str) -> np.ndarray:
    """A bev_gt PNG -> (X, Y) int32 labels 0, 1, 2."""
    labels = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if labels is None or labels.ndim != 2 or labels.dtype != np.uint8:
        raise DatasetError(f"{path}: cannot decode a single-channel 8-bit BEV map (sample {name})")
    if labels.max(initial=0) >= NUM_CLASSES:
        raise DatasetError(f"{path}: label {int(labels.max())} outside 0..{NUM_CLASSES - 1} (sample {name})")
    return labels.astype(np.int32)


def decoded_arrays(s: Sample, images: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "images": images,
        "intrinsics": s.intrinsics,
        "extrinsics": s.extrinsics,
        "target": s.target,
        "tokens": s.tokens,
        "points": s.points,
        "num_points": np.int32(s.num_points),
        "index": np.int32(s.index),
        "target_yaw": np.float32(s.target_yaw),
    }


@dataclasses.dataclass(frozen=True)
class PipelineSpec:
    """Where a pipeline stands in the global order of batches."""

    global_batch: int
    steps_per_epoch: int
    epochs: int
    process_index: int = 0
    process_count: int = 1

    @property
    def local_batch(self) -> int:
        return self.global_batch // self.process_count

    @property
    def total_steps(self) -> int:
        return self.steps_per_epoch * self.epochs


def make_spec(num_samples: int, global_batch: int, epochs: int, process_index: int = 0,
              process_count: int = 1) -> PipelineSpec:
    if global_batch % process_count:
        raise ConfigError(f"train.batch_size = {global_batch}: expected a multiple of the "
                         f"{process_count} JAX processes")
    steps = num_samples // global_batch
    if steps == 0:
        raise ConfigError(f"train.batch_size = {global_batch} is larger than the {num_samples} "
                         "training samples; lower it or add data")
    return PipelineSpec(global_batch, steps, epochs, process_index, process_count)


def make_dataset(samples: Sequence[Sample], cfg: DataConfig, spec: PipelineSpec, *, seed: int,
                 shuffle: bool = True) -> grain.MapDataset:
    """The random-access dataset of this process's local batches, over all epochs."""
    ds = grain.MapDataset.source(list(samples))
    if shuffle:
        ds = ds.shuffle(seed=seed)
    ds = ds.slice(slice(0, spec.steps_per_epoch * spec.global_batch)).repeat(spec.epochs)
    augmented = cfg.mirror_prob > 0 or cfg.color_jitter > 0
    ds = ds.map_with_index(DecodeAugmented(cfg, seed)) if augmented else ds.map(DecodeSample(cfg))
    ds = ds.batch(spec.local_batch, drop_remainder=True)
    if spec.process_count > 1:
        ds = ds.slice(slice(spec.process_index, None, spec.process_count))
    return ds


def make_iterator(samples: Sequence[Sample], cfg: DataConfig, spec: PipelineSpec, *, seed: int,
                  shuffle: bool = True, num_workers: int | None = None):
    """A checkpointable iterator over the local batches (grain DatasetIterator)."""
    read = grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=max(cfg.prefetch_buffer, 1))
    ds = make_dataset(samples, cfg, spec, seed=seed, shuffle=shuffle).to_iter_dataset(read)
    workers = cfg.num_workers if num_workers is None else num_workers
    if workers > 0:
        ds = ds.mp_prefetch(grain.multiprocessing.MultiprocessingOptions(
            num_workers=workers, per_worker_buffer_size=max(cfg.prefetch_buffer, 1)))
    return iter(ds)


def eval_batches(samples: Sequence[Sample], cfg: DataConfig, batch_size: int):
    """All samples in order, in batches of `batch_size` (the last one padded by repeating the
    final sample) with a boolean `mask` of real rows; decoded in this process."""
    decode = DecodeSample(cfg)
    for start in range(0, len(samples), batch_size):
        chunk = list(samples[start:start + batch_size])
        real = len(chunk)
        chunk += [chunk[-1]] * (batch_size - real)
        rows = [decode.map(s) for s in chunk]
        batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        batch["mask"] = np.arange(batch_size) < real
        yield batch
