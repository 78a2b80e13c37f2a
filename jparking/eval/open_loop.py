"""Open-loop scores of greedy plans on a dataset split: the one evaluator of the trainer's
validation (`greedy_*`, sharded over processes) and of `evaluate.py --open-loop` (Table II).

`greedy_open_loop(samples, cfg, batch_size, plan)` decodes every sample in order (eval batches
padded to `batch_size`, docs/metrics.md) with `plan(images, intrinsics, extrinsics, target)`
-> (raw points (B, P, 2), num_valid (B,)) and returns the mean L2 / Hausdorff / Fourier
difference over the real rows.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from jparking.config import Config
from jparking.eval.metrics import mean_metrics, open_loop_metrics

OPEN_LOOP_KEYS = ("l2", "hausdorff", "fourier")


def greedy_open_loop(samples: Sequence, cfg: Config, batch_size: int, plan: Callable,
                     on_batch: Callable[[], None] | None = None) -> dict:
    from jparking.data.pipeline import eval_batches
    from jparking.models.parking_model import model_target

    rows = {k: [] for k in OPEN_LOOP_KEYS}
    for batch in eval_batches(samples, cfg.data, batch_size):
        mask = batch["mask"]
        raw, num_valid = plan(batch["images"], batch["intrinsics"], batch["extrinsics"],
                              np.asarray(model_target(cfg, batch)))
        m = open_loop_metrics(np.asarray(raw)[mask], np.asarray(num_valid)[mask], batch["points"][mask],
                              batch["num_points"][mask])
        for k in rows:
            rows[k].append(m[k])
        if on_batch is not None:
            on_batch()
    return mean_metrics({k: np.concatenate(v) for k, v in rows.items()})
