"""Optimisers and learning-rate schedules (docs/design.md §5).

The reference uses PyTorch Adam with `weight_decay`, which adds wd·θ to the gradient *before*
the Adam moments (L2 regularisation, not AdamW), and a CosineAnnealingLR stepped once per epoch:
lr(e) = lr0 · (1 + cos(π·e / epochs)) / 2 for epoch e = step // steps_per_epoch.

A run's schedule numbers (peak rate, epochs, steps per epoch: `schedule_values`) may be arrays:
the trainer passes them to its train step as an argument, so that runs that differ only in them
(a closed-loop learning round's fine-tuning after behaviour cloning) run one compiled program.
The optimiser state's tree does not depend on them.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import optax

from jparking.config import TrainConfig


def schedule_values(cfg: TrainConfig, steps_per_epoch: int) -> dict[str, np.ndarray]:
    """The numbers a run's schedule is made of, as the arrays its train step takes."""
    return {"learning_rate": np.float32(cfg.learning_rate), "epochs": np.int32(cfg.epochs),
            "steps_per_epoch": np.int32(steps_per_epoch)}


def make_schedule(cfg: TrainConfig, steps_per_epoch: int | None = None, values: dict | None = None) -> optax.Schedule:
    """lr(step) of `cfg.schedule` (with `cfg.warmup_steps` of linear warm-up before it), from
    `values` (`schedule_values`; concrete or traced) or else from cfg and `steps_per_epoch`."""
    v = schedule_values(cfg, steps_per_epoch) if values is None else values
    lr, epochs, per_epoch = v["learning_rate"], v["epochs"], v["steps_per_epoch"]
    if cfg.schedule == "cosine_epoch":
        def sched(step):
            epoch = jnp.floor_divide(step, per_epoch)
            return lr * 0.5 * (1.0 + jnp.cos(jnp.pi * epoch / epochs))
    elif cfg.schedule == "cosine_step":  # optax.cosine_decay_schedule(lr, total), total an array
        def sched(step):
            total = jnp.maximum(epochs * per_epoch, 1)
            return lr * 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.minimum(step, total) / total))
    else:
        def sched(step):
            return jnp.full((), lr, jnp.float32)
    if cfg.warmup_steps:
        warm = optax.linear_schedule(0.0, lr, cfg.warmup_steps)
        sched = optax.join_schedules([warm, sched], [cfg.warmup_steps])
    return sched


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int | None = None,
                   values: dict | None = None) -> optax.GradientTransformation:
    """The run's optimiser; its schedule from `values` or cfg and `steps_per_epoch` (as
    `make_schedule`). The state's tree is the same for every schedule's numbers."""
    sched = make_schedule(cfg, steps_per_epoch, values)
    parts = []
    if cfg.grad_clip_norm:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
    if cfg.optimizer == "adam_l2":
        if cfg.weight_decay:
            parts.append(optax.add_decayed_weights(cfg.weight_decay))
        # PyTorch Adam defaults: b1 0.9, b2 0.999, eps 1e-8 added outside the square root.
        parts += [optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8), optax.scale_by_learning_rate(sched)]
    elif cfg.optimizer == "sgd":
        if cfg.weight_decay:
            parts.append(optax.add_decayed_weights(cfg.weight_decay))
        parts.append(optax.sgd(sched, momentum=0.9))
    else:
        parts.append(optax.adamw(sched, weight_decay=cfg.weight_decay))
    return optax.chain(*parts)
