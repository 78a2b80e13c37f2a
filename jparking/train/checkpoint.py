"""Checkpoints of a run directory, with orbax.

```
<workdir>/config.yaml                      the resolved config of the run
<workdir>/checkpoints/latest/<step>/       the latest state (kept: 1), saved at every epoch end,
                                           every `save_every_steps` and on SIGTERM/SIGINT
<workdir>/checkpoints/best/<step>/         the `keep_best` best by validation loss
    variables/   params + batch_stats      (all a planner needs; with train.ema_decay the
                                           parameters' moving average)
    train/       opt_state, step, rng      (what resuming needs besides; with train.ema_decay
                                           also the raw params the optimiser steps)
    meta/        JSON: epoch, step, the grain iterator state, validation loss
```
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from jparking.config import Config, load_config
from jparking.errors import UserError


def _options(max_to_keep: int, best: bool, timeout_s: int = 1200) -> ocp.CheckpointManagerOptions:
    # Both managers save the same step at an epoch end, and orbax names its cross-process
    # barriers by the step: without a prefix of their own the second save of a process that is
    # ahead of the others meets the first one's barrier still open ("already ongoing") and fails.
    # `timeout_s` bounds the wait of a background save for the other processes.
    kw: dict[str, Any] = dict(
        max_to_keep=max_to_keep, create=True, enable_async_checkpointing=True,
        async_options=ocp.options.AsyncOptions(timeout_secs=int(timeout_s)),
        multiprocessing_options=ocp.options.MultiprocessingOptions(barrier_sync_key_prefix="best" if best else "latest"))
    if best:
        kw.update(best_fn=lambda m: m["val_loss"], best_mode="min", keep_checkpoints_without_metrics=False)
    return ocp.CheckpointManagerOptions(**kw)


class RunCheckpoints:
    """The latest and best checkpoint managers of one run directory; a save waits at most
    `timeout_s` seconds for the other processes (train.barrier_timeout_s)."""

    def __init__(self, workdir: str | Path, keep_best: int = 3, timeout_s: int = 1200):
        root = Path(workdir).absolute() / "checkpoints"
        self.latest = ocp.CheckpointManager(root / "latest", options=_options(1, best=False, timeout_s=timeout_s))
        self.best = ocp.CheckpointManager(root / "best", options=_options(keep_best, best=True, timeout_s=timeout_s))

    @staticmethod
    def _args(variables, train, meta):
        return ocp.args.Composite(variables=ocp.args.StandardSave(variables),
                                  train=ocp.args.StandardSave(train), meta=ocp.args.JsonSave(meta))

    def save_latest(self, step: int, variables, train, meta: dict) -> None:
        if step in self.latest.all_steps():
            return
        self.latest.save(step, args=self._args(variables, train, meta), force=True)

    def save_best(self, step: int, variables, train, meta: dict, val_loss: float) -> None:
        if step in self.best.all_steps():
            return
        self.best.save(step, args=self._args(variables, train, meta), metrics={"val_loss": float(val_loss)},
                       force=True)

    def restore_latest(self, abstract_variables, abstract_train):
        step = self.latest.latest_step()
        if step is None:
            return None
        try:
            got = self.latest.restore(step, args=ocp.args.Composite(
                variables=ocp.args.StandardRestore(abstract_variables),
                train=ocp.args.StandardRestore(abstract_train), meta=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as e:
            where = Path(self.latest.directory) / str(step)
            raise UserError(f"checkpoint {where} does not match this run's train state (the network, "
                            "the optimiser or train.ema_decay changed since it was saved?): "
                            f"{str(e).splitlines()[0][:400]}") from None
        return got["variables"], got["train"], got["meta"]

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def resolve_checkpoint(workdir: str | Path, checkpoint: str = "best") -> Path:
    """The step directory named by `checkpoint`: "best", "latest" or a path to a step directory."""
    root = Path(workdir) / "checkpoints"
    if checkpoint in ("best", "latest"):
        if not (root / checkpoint).is_dir():
            raise FileNotFoundError(f"{root / checkpoint}: no checkpoints in workdir {workdir}")
        options = _options(100, best=checkpoint == "best")
        mngr = ocp.CheckpointManager((root / checkpoint).absolute(), options=options)
        step = mngr.best_step() if checkpoint == "best" else mngr.latest_step()
        mngr.close()
        if step is None and checkpoint == "best":
            return resolve_checkpoint(workdir, "latest")  # no validation yet
        if step is None:
            raise FileNotFoundError(f"{root / checkpoint}: no finished checkpoint")
        return (root / checkpoint / str(step)).absolute()
    path = Path(checkpoint).absolute()
    if not (path / "variables").is_dir():
        raise FileNotFoundError(f"--checkpoint {checkpoint}: not a checkpoint step directory "
                                "(expected a folder holding variables/)")
    return path


def load_for_inference(workdir: str | Path, checkpoint: str = "best", cfg: Config | None = None,
                       overrides: list[str] | tuple[str, ...] = ()):
    """(cfg, variables) of a run: its config.yaml (with `key=value` overrides, unless `cfg` is
    given) and the params + batch_stats of a checkpoint.

    A missing run, config or checkpoint is a FileNotFoundError; a checkpoint whose tree does not
    match the config's network is a UserError naming both.
    """
    from jparking.models import init_variables  # the model is only needed here

    workdir = Path(workdir)
    if cfg is None:
        cfg_path = workdir / "config.yaml"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"{cfg_path}: not a jparking run directory (no config.yaml)")
        cfg = load_config(cfg_path, overrides)
    step_dir = resolve_checkpoint(workdir, checkpoint)
    abstract = jax.eval_shape(lambda: init_variables(cfg, jax.random.PRNGKey(0), batch_size=1))
    # Restore onto this process's first device, whatever topology wrote the checkpoint (a
    # multi-process run records its own).
    one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), abstract)
    return cfg, restore_variables(step_dir, abstract, f"the network of config {workdir / 'config.yaml'}")


def restore_variables(step_dir: str | Path, abstract, what: str = "the config's network"):
    """The params + batch_stats saved in checkpoint step directory `step_dir`, restored onto
    `abstract` (its shapes, dtypes and shardings); a UserError naming both when they differ."""
    step_dir = Path(step_dir).absolute()
    if not (step_dir / "variables").is_dir():
        raise FileNotFoundError(f"{step_dir}: not a checkpoint step directory (expected a folder holding variables/)")
    ckptr = ocp.StandardCheckpointer()
    try:
        variables = ckptr.restore(step_dir / "variables", abstract)
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"checkpoint {step_dir} does not match {what}: {str(e).splitlines()[0][:400]}") from None
    finally:
        ckptr.close()
    _check_shapes(abstract, variables, step_dir)
    return variables


def module_of(name: str) -> str:
    """The top-level module of a variables tree's array named by `jax.tree_util.keystr`:
    "['params']['trajectory_decoder']['...']" -> "trajectory_decoder"."""
    parts = name.split("]")
    return parts[1].strip("['") if len(parts) > 2 else ""


def restore_matching(source: str | Path, fresh, modules: tuple[str, ...] = ()) -> tuple[Any, list[str], list[str]]:
    """The variables `fresh` with the values a checkpoint holds under the same names.

    `source` is a run directory (its best checkpoint) or a checkpoint step directory; `fresh`
    a freshly initialised variables tree (its shapes, dtypes and shardings are what is restored
    onto); `modules` the top-level modules (the key under 'params' / 'batch_stats') to take
    arrays of, empty: all. Returns (variables, the names taken from the checkpoint, the names
    kept fresh). A name of both with another shape, a module neither holds, or a checkpoint with
    none of the names is a UserError.
    """
    src = Path(source)
    if (src / "checkpoints").is_dir():
        step_dir = resolve_checkpoint(src, "best")
    elif (src / "variables").is_dir():
        step_dir = src.absolute()
    else:
        raise FileNotFoundError(f"train.init_from {source}: expected a run directory (holding checkpoints/) or a "
                                "checkpoint step directory (holding variables/)")
    keystr = jax.tree_util.keystr
    leaves, treedef = jax.tree_util.tree_flatten_with_path(fresh)
    have = {keystr(p): x for p, x in leaves}
    present = {module_of(n) for n in have}
    unknown = sorted(set(modules) - present)
    if unknown:
        raise UserError(f"train.init_from_modules: {unknown} not modules of this config's network "
                        f"(it has {sorted(present)})")
    ckptr = ocp.StandardCheckpointer()
    try:
        saved = ckptr.metadata(step_dir / "variables")
        saved = getattr(saved, "item_metadata", saved)  # orbax's StepMetadata, or the tree itself
        saved_leaves, saved_def = jax.tree_util.tree_flatten_with_path(saved)
        shapes = {keystr(p): (tuple(m.shape), m.dtype) for p, m in saved_leaves}
        for name, x in have.items():
            if name in shapes and shapes[name][0] != tuple(x.shape):
                raise UserError(f"train.init_from {source}: {name} has shape {shapes[name][0]} in {step_dir}, "
                                f"this config's network expects {tuple(x.shape)}")
        taken = [n for n in have if n in shapes and (not modules or module_of(n) in modules)]
        if not taken:
            raise UserError(f"train.init_from {source}: {step_dir} holds none of this config's network's arrays")
        # the whole saved tree, the shared arrays onto the fresh ones' shardings and dtypes
        target = saved_def.unflatten([
            jax.ShapeDtypeStruct(have[n].shape, have[n].dtype, sharding=have[n].sharding) if n in have
            else jax.ShapeDtypeStruct(*shapes[n]) for n in shapes])
        got = ckptr.restore(step_dir / "variables", target)
    finally:
        ckptr.close()
    got = {keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(got)[0]}
    use = set(taken)
    merged = treedef.unflatten([got[n] if n in use else x for n, x in have.items()])
    return merged, taken, [n for n in have if n not in use]


def _check_shapes(abstract, restored, where) -> None:
    a = jax.tree_util.tree_flatten_with_path(abstract)[0]
    r = jax.tree_util.tree_flatten_with_path(restored)[0]
    if len(a) != len(r):
        raise UserError(f"checkpoint {where}: {len(r)} arrays, the config's network has {len(a)}")
    for (pa, xa), (_, xr) in zip(a, r):
        if tuple(xa.shape) != tuple(xr.shape):
            raise UserError(f"checkpoint {where}: {jax.tree_util.keystr(pa)} has shape {tuple(xr.shape)}, "
                             f"the config's network expects {tuple(xa.shape)}")
