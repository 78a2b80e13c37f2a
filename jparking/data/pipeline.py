"""The grain input pipeline: samples -> shuffle(seed) -> decode in workers -> batch -> prefetch.

```
MapDataset.source(samples)
  .shuffle(seed)                      # a new permutation every epoch (seed folded with it)
  .slice(: steps_per_epoch·B)         # whole global batches per epoch, no straddling
  .repeat(epochs)
  .map(DecodeSample)                  # PNG -> nearest resize (OpenCV), uint8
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
    ds = ds.map(DecodeSample(cfg)).batch(spec.local_batch, drop_remainder=True)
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
