"""The training loop: `train_and_evaluate(cfg, workdir, data_dir)`.

Read top to bottom: mesh, input, optimiser, programs, state, checkpoint, validation, loop.
One code path serves one device, many devices and many processes: a 1-D `Mesh` over every
device of every process with the batch sharded along its "data" axis and the parameters
replicated; under `jit` the BatchNorm statistics are then over the global batch.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from jparking.config import DATA_LOADER_FIELDS, Config, ConfigError, save_config
from jparking.data.pipeline import eval_batches, make_iterator, make_spec
from jparking.data.reader import scan_split
from jparking.errors import UserError
from jparking.eval.bev_seg import plot_bev_seg
from jparking.eval.depth_plot import plot_depth
from jparking.eval.open_loop import greedy_open_loop
from jparking.eval.metrics import BEV_CLASSES, bev_confusion, bev_seg_metrics, mean_metrics, open_loop_metrics
from jparking.hostmem import release_free_memory
from jparking.kernels import resolve_config
from jparking.models import ParkingModel, make_plan_fn
from jparking.sim.bev_map import BevGrid
from jparking.train import losses
from jparking.train.checkpoint import RunCheckpoints
from jparking.train.distributed import CompiledTogether, PeerLost, Watchdog, barrier, is_peer_error, test_delay
from jparking.train.optim import make_optimizer, schedule_values
from jparking.train.state import TrainState, initial_state, update_ema

log = logging.getLogger("jparking.train")


class NonFiniteLoss(RuntimeError):
    pass


class DeviceFeed:
    """Global batches sent to the devices ahead of the step that trains on them.

    `fill()` (called right after a step is dispatched, while it runs) reads up to `depth`
    batches from the input iterator and starts their transfers (`put`); `next()` hands the
    oldest over. Each batch is kept with the iterator's state from just before it was read, so
    `get_state()` is the position of the first batch not yet trained on: a checkpoint taken
    with batches in flight resumes with exactly those batches. At most `remaining` batches are
    read (never past the run's last step)."""

    def __init__(self, it, put, depth: int, remaining: int):
        self.it, self.put, self.depth, self.remaining = it, put, max(int(depth), 1), int(remaining)
        self.queue: collections.deque = collections.deque()

    def fill(self) -> None:
        while len(self.queue) < self.depth and self.remaining > 0:
            state = self.it.get_state()
            self.queue.append((state, self.put(next(self.it))))
            self.remaining -= 1

    def next(self) -> dict:
        self.fill()
        return self.queue.popleft()[1]

    def get_state(self):
        return self.queue[0][0] if self.queue else self.it.get_state()


def make_train_step(cfg: Config, model: ParkingModel):
    """train_step(state, batch, schedule) -> (state, metrics); pure, to be jitted with donated
    state. `schedule` is the run's `optim.schedule_values` (arrays): runs that differ only in
    their learning rate, epochs or steps per epoch share the compiled step."""

    def train_step(state: TrainState, batch: dict, schedule: dict):
        tx = make_optimizer(cfg.train, values=schedule)
        rng = jax.random.fold_in(state.rng, state.step)
        k_drop, k_noise = jax.random.split(rng)
        inputs = batch
        if cfg.train.token_input_noise > 0:  # the targets stay exact: the loss reads `batch`
            tokens = losses.perturb_input_tokens(batch["tokens"], jax.random.fold_in(k_noise, 1),
                                                 cfg.train.token_input_noise, cfg.data.token_nums)
            inputs = {**batch, "tokens": tokens}

        def objective(params):
            out, mutated = model.apply({"params": params, "batch_stats": state.batch_stats}, inputs,
                                       train=True, rngs={"dropout": k_drop, "noise": k_noise},
                                       mutable=["batch_stats"])
            terms = losses.loss_terms(cfg, out, batch)
            return terms["loss"], (terms, mutated.get("batch_stats", state.batch_stats))

        (_, (terms, batch_stats)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # the updated parameters' norm: finite exactly when they all are (checked before a save)
        metrics = {**terms, "grad_norm": optax.tree.norm(grads), "param_norm": optax.tree.norm(params)}
        return state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                             opt_state=opt_state, ema=update_ema(cfg, state, params)), metrics

    return train_step


def make_eval_step(cfg: Config, model: ParkingModel):
    def eval_step(variables, batch):
        out = model.apply(variables, batch, train=False)
        total, weight = losses.per_sample_loss(cfg, out, batch)
        pred, gt, valid = losses.teacher_forced_points(cfg, out, batch)
        res = {"loss_sum": total, "weight": weight, "pred": pred, "gt": gt, "valid": valid}
        if cfg.model.bev_seg_head:
            res["bev_seg_sum"], res["bev_seg_weight"] = losses.bev_seg_per_sample(cfg, out, batch)
            res["bev_pred"] = jnp.argmax(out["bev_logits"], axis=-1).astype(jnp.int8)
        if cfg.train.depth_weight > 0:
            res["depth_sum"], res["depth_cells"], res["depth_near"] = losses.depth_per_sample(cfg, out, batch)
            lo, _, step = cfg.model.d_bound
            res["depth_pred"] = lo + step * jnp.argmax(out["depth_logits"], axis=-1).astype(jnp.float32)
            _, scored = losses.depth_bins_of(cfg, batch["depth_gt"].astype(jnp.float32))
            res["depth_scored"] = jnp.where(scored, batch["depth_gt"], 0.0)  # 0: not scored (drawn grey)
        if cfg.model.heading_head:
            res["heading_se"], res["heading_err_deg"] = losses.heading_per_sample(out, batch, losses.heading_axial(cfg))
        return res

    return eval_step


# Settings the jitted programs do not read (where the data lies and how it is loaded, how often
# to validate, the training seed: it sets the initial parameters, the state's key and the data
# order, all on the host; the warm start's checkpoint) or read as arguments (the schedule's
# numbers, `optim.schedule_values`): runs that differ only in them share one set of programs
# per process, compiled once. Behaviour cloning and a closed-loop learning round's fine-tuning
# (other data, epochs and rate), or the trainings of one recipe with other seeds
# (`jparking.train.replicate`), are such runs.
_HOST_ONLY = {"data": DATA_LOADER_FIELDS, "train": ("epochs", "learning_rate", "val_every_epochs", "seed",
                                                   "init_from", "init_from_modules")}


@dataclasses.dataclass
class _Programs:
    train_step: Any
    eval_step: Any
    greedy: Any
    any_flag: Any
    compiled: dict[str, set] = dataclasses.field(default_factory=lambda: collections.defaultdict(set))


_PROGRAMS: dict = {}


def _programs(cfg: Config, mesh: Mesh) -> _Programs:
    """The jitted programs of a run of `cfg` on `mesh`, shared with this process's earlier runs
    of the same network (`_HOST_ONLY`); `compiled` records the argument shapes each one has
    compiled for (and, with several processes, met the others after: `CompiledTogether`)."""
    blank = {section: dataclasses.replace(getattr(cfg, section), **{
        k: getattr(type(getattr(cfg, section)), k) for k in keys}) for section, keys in _HOST_ONLY.items()}
    key = (cfg.replace(**blank), tuple(d.id for d in mesh.devices.flat))
    if key not in _PROGRAMS:
        model = ParkingModel(cfg)
        replicated, data_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
        _PROGRAMS[key] = _Programs(
            train_step=jax.jit(make_train_step(cfg, model), donate_argnums=0,
                               in_shardings=(replicated, data_sharding, replicated),
                               out_shardings=(replicated, replicated)),
            eval_step=jax.jit(make_eval_step(cfg, model), in_shardings=(replicated, data_sharding),
                              out_shardings=replicated),
            # greedy decoding over the same sharded batches as eval_step: every process decodes its rows
            greedy=jax.jit(make_plan_fn(cfg), in_shardings=(replicated,) + (data_sharding,) * 4,
                           out_shardings=replicated),
            # the processes agree on stopping: any process's flag stops them all at the same step
            any_flag=jax.jit(lambda flags: jnp.max(flags), in_shardings=data_sharding, out_shardings=replicated))
        while len(_PROGRAMS) > 4:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
    return _PROGRAMS[key]


def _data_dir(cfg: Config, workdir: Path, data_dir: str | None) -> Path:
    if data_dir:
        return Path(data_dir)
    if cfg.data.data_dir:
        return Path(cfg.data.data_dir)
    return workdir / "data"


def ensure_dataset(cfg: Config, data_dir: Path, watchdog: Watchdog | None = None, progress: bool = True,
                   *, hint: str = "pass --data DIR or set data.source: synthetic") -> None:
    """Generate the synthetic dataset when the config asks for it and the folder holds none.

    A generated dataset is marked complete by `<data_dir>/GENERATED.json`; a folder without the
    mark (an interrupted generation) is generated anew. With several processes each writes its
    shard (`generate_dataset(shard=(k, N))`, the bytes one process would write) into the folder
    they share, and they meet at coordination-service barriers bounded by
    `train.barrier_timeout_s` (`distributed.barrier`); `watchdog` hears of every task written;
    `progress` False: no progress bar; `hint` ends the error of a missing dataset (what to do).
    """
    marker = data_dir / "GENERATED.json"
    train_dir = data_dir / cfg.data.train_split
    have = train_dir.is_dir() and any(train_dir.iterdir())
    if cfg.data.source != "synthetic":
        if not have:
            raise FileNotFoundError(f"{data_dir}: no dataset (expected {train_dir}/<scene>/<task>); {hint}")
        return
    if have and marker.is_file():
        return
    if have and not any(p.is_file() for p in data_dir.rglob("scene.json")):
        return  # a dataset from elsewhere (not the simulator's): use it as it is
    from jparking.sim.generate import check_dataset, generate_dataset

    k, n = jax.process_index(), jax.process_count()
    splits = (cfg.data.train_split, cfg.data.val_split)
    args = (cfg.sim.train_tasks, cfg.sim.val_tasks, cfg.sim.seed)
    timeout = cfg.train.barrier_timeout_s
    if k == 0 and have:  # an interrupted generation: begin anew
        for split in splits:
            shutil.rmtree(data_dir / split, ignore_errors=True)
    barrier("jparking: dataset folder ready", timeout, f"process 0 to clear {data_dir}")
    log.info("generating the synthetic dataset in %s%s", data_dir, f" (shard {k} of {n})" if n > 1 else "")
    test_delay("JPARKING_TEST_GENERATE_DELAY_S")
    generate_dataset(data_dir, *args, scenes=cfg.sim.scenes, workers=cfg.sim.workers, sim_cfg=cfg.sim,
                     progress=progress and k == 0, split_dirs=splits,
                     bev_grid=BevGrid.from_model(cfg.model), shard=(k, n) if n > 1 else None,
                     on_task=None if watchdog is None else lambda: watchdog.progress("a dataset task written"))
    barrier("jparking: dataset generated", timeout, f"the other processes to write their shards of {data_dir}")
    if n > 1:
        problems = check_dataset(data_dir, *args, scenes=cfg.sim.scenes, split_dirs=splits)
        if problems:
            raise UserError(f"process {k}: {data_dir} is not complete after every process wrote its shard "
                            f"(every process must see the same folder: a shared file system): {problems[0]}"
                            + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    if k == 0:
        marker.write_text(json.dumps({"train_tasks": cfg.sim.train_tasks, "val_tasks": cfg.sim.val_tasks,
                                      "seed": cfg.sim.seed, "scenes": list(cfg.sim.scenes)}))


class _StopFlag:
    """SIGTERM/SIGINT set a flag; the loop saves and exits at the next step boundary (every
    process at the same one: the loop all-reduces the flag). A second signal exits at once,
    without saving."""

    def __init__(self):
        self.raised = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.raised is not None:
            from jparking.train.distributed import exit_now
            exit_now(f"process {jax.process_index()}: second signal ({name}) while stopping: exiting without "
                     "saving", 128 + signum)
        self.raised = name

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class MetricWriter:
    """JSON lines + TensorBoard event files, from process 0 only."""

    def __init__(self, workdir: Path, enabled: bool):
        self.enabled = enabled
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        self.jsonl = open(workdir / "metrics.jsonl", "a")
        self.tb = SummaryWriter(str(workdir / "tb"))

    def write(self, step: int, kind: str, values: dict) -> None:
        if not self.enabled:
            return
        rec = {"step": step, "kind": kind, "time": time.time(), **{k: float(v) for k, v in values.items()}}
        self.jsonl.write(json.dumps(rec) + "\n")
        self.jsonl.flush()
        for k, v in values.items():
            self.tb.add_scalar(f"{kind}/{k}", float(v), step)

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            self.tb.close()


def train_and_evaluate(cfg: Config, workdir: str | Path, data_dir: str | None = None,
                       *, max_steps: int | None = None, init_from: str | Path | None = None,
                       progress: bool = True) -> dict:
    """Train `cfg` in `workdir`, resuming from its latest checkpoint; returns the last metrics.

    `max_steps` stops early after that many global steps in total (tests, smoke runs).
    `init_from` (a checkpoint step directory) warm-starts a run that has no checkpoint of its
    own yet: its params and BatchNorm statistics, with a fresh optimiser and step 0
    (fine-tuning, e.g. a closed-loop learning round); a run that resumes ignores it.
    `progress` False: no progress bars (the per-epoch validation lines and metrics.jsonl stay).
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    main = jax.process_index() == 0
    multi = jax.process_count() > 1
    cfg = resolve_config(cfg)  # model.kernels "auto" -> this backend's; config.yaml records it
    if main:
        save_config(cfg, workdir / "config.yaml")
    # Bounds every wait for the other processes (distributed.py); a single process has none.
    watchdog = Watchdog(cfg.train.barrier_timeout_s, workdir.absolute() / "checkpoints/latest", enabled=multi)

    # ------------------------------------------------------------------ mesh
    devices = np.array(jax.devices())
    mesh = Mesh(devices, ("data",))
    n_dev = devices.size
    if cfg.train.batch_size % n_dev:
        raise ConfigError(f"train.batch_size = {cfg.train.batch_size}: expected a multiple of the "
                         f"{n_dev} devices")
    replicated = NamedSharding(mesh, P())
    data_sharding = NamedSharding(mesh, P("data"))

    # ------------------------------------------------------------------ input
    ddir = _data_dir(cfg, workdir, data_dir)
    ensure_dataset(cfg, ddir, watchdog, progress)
    bev_grid = BevGrid.from_model(cfg.model) if cfg.model.bev_seg_head else None  # read bev_gt maps
    depth_ds = cfg.model.bev_down_sample if cfg.train.depth_weight > 0 else 0  # read depth_gt maps
    train_samples, train_skips = scan_split(ddir, cfg.data.train_split, cfg.data, bev_grid, depth_ds)
    val_split = cfg.data.val_split
    val_samples, val_skips = (scan_split(ddir, val_split, cfg.data, bev_grid, depth_ds)
                              if (ddir / val_split).is_dir() else ([], []))
    if main:
        log.info("data %s: %d train samples (%d skipped), %d val samples (%d skipped)", ddir,
                 len(train_samples), len(train_skips), len(val_samples), len(val_skips))
    spec = make_spec(len(train_samples), cfg.train.batch_size, cfg.train.epochs,
                     jax.process_index(), jax.process_count())

    # ------------------------------------------------------------------ optimiser
    tx = make_optimizer(cfg.train, spec.steps_per_epoch)
    schedule = jax.device_put(schedule_values(cfg.train, spec.steps_per_epoch), replicated)

    # ------------------------------------------------------------------ programs
    # Each compiled on its first call with new shapes (this process's earlier runs of the same
    # network compiled them already); with several processes all of them then meet before its
    # first collective (`CompiledTogether`).
    programs = _programs(cfg, mesh)
    timeout = cfg.train.barrier_timeout_s
    train_step, eval_step, greedy, any_flag = (
        CompiledTogether(fn, what, timeout, watchdog, programs.compiled[what])
        for what, fn in (("the train step", programs.train_step), ("the validation step", programs.eval_step),
                         ("greedy decoding", programs.greedy), ("the stop flag's reduction", programs.any_flag)))

    # ------------------------------------------------------------------ state
    # The state's shapes; its values come from a checkpoint, from `init_from`, or else from a
    # fresh initialisation (the network's init compiled for a fast compile: it runs once).
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated),
                            jax.eval_shape(lambda: initial_state(cfg, tx)))

    def fresh_state() -> TrainState:
        with watchdog.working("initialising the model"):
            init = jax.jit(lambda: initial_state(cfg, tx), out_shardings=replicated).lower()
            return init.compile(compiler_options={"xla_backend_optimization_level": 0})()

    def to_global(batch: dict) -> dict:
        return {k: jax.make_array_from_process_local_data(data_sharding, v) for k, v in batch.items()}

    def local_rows(batch: dict) -> dict:
        """This process's rows of a global batch that every process holds whole."""
        b = cfg.train.batch_size // jax.process_count()
        lo = jax.process_index() * b
        return {k: v[lo:lo + b] for k, v in batch.items()}

    def agree(flag: bool) -> bool:
        if not multi:
            return flag
        local = np.full((len(jax.local_devices()),), int(flag), np.int32)
        return bool(jax.device_get(any_flag(jax.make_array_from_process_local_data(data_sharding, local))))

    # ------------------------------------------------------------------ checkpoint
    ckpts = RunCheckpoints(workdir, cfg.train.keep_best, cfg.train.barrier_timeout_s)
    data_state = None
    restored = ckpts.restore_latest(abstract.variables, abstract.train_part())
    if restored is not None:
        variables, train_part, meta = restored
        state = TrainState.from_parts(variables, train_part)
        data_state = meta["data_state"]
        if main:
            log.info("resumed from %s at step %d (epoch %d)", workdir / "checkpoints/latest",
                     meta["step"], meta["epoch"])
    elif init_from is not None:
        from jparking.train.checkpoint import restore_variables
        variables = restore_variables(init_from, abstract.variables)
        with watchdog.working("initialising the training state"):
            state = jax.jit(lambda v: initial_state(cfg, tx, v), out_shardings=replicated)(variables)
        if main:
            log.info("initialised from %s", init_from)
    elif cfg.train.init_from:
        from jparking.train.checkpoint import module_of, restore_matching
        state = fresh_state()
        variables, taken, kept = restore_matching(cfg.train.init_from, state.variables, cfg.train.init_from_modules)
        with watchdog.working("initialising the training state"):
            state = jax.jit(lambda v: initial_state(cfg, tx, v), out_shardings=replicated)(variables)
        if main:
            fresh_modules = sorted({module_of(n) for n in kept})
            log.info("initialised %d of %d arrays from train.init_from %s%s", len(taken), len(taken) + len(kept),
                     cfg.train.init_from, f"; kept fresh: {', '.join(fresh_modules)}" if kept else "")
    else:
        state = fresh_state()

    it = make_iterator(train_samples, cfg.data, spec, seed=cfg.train.seed)
    if data_state is not None:
        it.set_state(data_state)

    def save(step: int, val_loss: float | None = None, epoch: int | None = None):
        if step in (ckpts.latest if val_loss is None else ckpts.best).all_steps():
            return
        test_delay()
        meta = {"step": step, "epoch": step // spec.steps_per_epoch if epoch is None else epoch,
                "data_state": feed.get_state(), "val_loss": val_loss}
        if val_loss is None:
            ckpts.save_latest(step, state.variables, state.train_part(), meta)
        else:
            ckpts.save_best(step, state.variables, state.train_part(), meta, val_loss)
        watchdog.progress(f"{'best' if val_loss is not None else 'latest'} checkpoint {step} started")

    # ------------------------------------------------------------------ validation
    # Validation samples drawn in bev_seg.png / depth.png (spread over the split), with the BEV
    # head / the depth loss.
    pictured = set(np.linspace(0, len(val_samples) - 1, min(4, len(val_samples))).astype(int).tolist())

    def validate(variables) -> dict:
        if not val_samples:
            return {}
        test_delay()
        sum_keys = ("loss_sum", "weight") + (("bev_seg_sum", "bev_seg_weight") if cfg.model.bev_seg_head else ())
        sum_keys += ("heading_se", "heading_err_deg") if cfg.model.heading_head else ()
        sum_keys += ("depth_sum", "depth_cells", "depth_near") if cfg.train.depth_weight > 0 else ()
        sums = dict.fromkeys(sum_keys, 0.0)
        per = {"l2": [], "hausdorff": [], "fourier": []}
        confusion = np.zeros((len(BEV_CLASSES),) * 2, np.int64)
        shown = []  # (index, true map, predicted map)
        shown_depth = []  # (index, true depths, predicted depths)
        for start, batch in zip(range(0, len(val_samples), cfg.train.batch_size),
                                eval_batches(val_samples, cfg.data, cfg.train.batch_size)):
            mask = batch.pop("mask")
            got = jax.device_get(eval_step(variables, to_global(local_rows(batch))))
            for k in sum_keys:
                sums[k] += float(np.sum(got[k][mask]))
            m = open_loop_metrics(got["pred"][mask], got["valid"][mask], got["gt"][mask], batch["num_points"][mask])
            for k in per:
                per[k].append(m[k])
            if cfg.model.bev_seg_head:
                confusion += bev_confusion(got["bev_pred"][mask], batch["bev_gt"][mask])
                shown += [(start + r, batch["bev_gt"][r], got["bev_pred"][r]) for r in range(int(mask.sum()))
                          if start + r in pictured]
            if cfg.train.depth_weight > 0:
                shown_depth += [(start + r, got["depth_scored"][r], got["depth_pred"][r])
                                for r in range(int(mask.sum())) if start + r in pictured]
            watchdog.progress("a validation batch")
        out = {"loss": sums["loss_sum"] / max(sums["weight"], 1.0)}
        if cfg.model.heading_head:
            out["heading_loss"] = sums["heading_se"] / len(val_samples)
            out["heading_error_deg"] = sums["heading_err_deg"] / len(val_samples)
        if cfg.train.depth_weight > 0:
            out["depth_loss"] = sums["depth_sum"] / max(sums["depth_cells"], 1.0)
            out["depth_within_1bin"] = sums["depth_near"] / max(sums["depth_cells"], 1.0)
            if main:
                plot_depth([t for _, t, _ in shown_depth], [p for _, _, p in shown_depth], cfg.model.d_bound[1],
                           workdir / "depth.png", titles=[val_samples[i].name.split("/")[-1] for i, _, _ in shown_depth])
        if cfg.model.bev_seg_head:
            out["bev_seg_loss"] = sums["bev_seg_sum"] / max(sums["bev_seg_weight"], 1e-9)
            out.update(bev_seg_metrics(confusion))
            if main:
                plot_bev_seg([t for _, t, _ in shown], [p for _, _, p in shown], cfg.model.bev_x_bound,
                             cfg.model.bev_y_bound, workdir / "bev_seg.png",
                             titles=[val_samples[i].name.split("/")[-1] for i, _, _ in shown])
        out.update({f"tf_{k}": v for k, v in mean_metrics({k: np.concatenate(v) for k, v in per.items()}).items()})
        n = len(val_samples) if cfg.train.val_greedy_samples == 0 else min(cfg.train.val_greedy_samples, len(val_samples))

        def plan(images, intrinsics, extrinsics, target):  # every process decodes its rows
            g = to_global(local_rows({"images": images, "intrinsics": intrinsics, "extrinsics": extrinsics,
                                      "target": target}))
            res = jax.device_get(greedy(variables, g["images"], g["intrinsics"], g["extrinsics"], g["target"]))
            return res.raw_points, res.num_valid

        greedy_scores = greedy_open_loop(val_samples[:n], cfg, cfg.train.batch_size, plan,
                                         on_batch=lambda: watchdog.progress("a greedy validation batch"))
        out.update({f"greedy_{k}": v for k, v in greedy_scores.items()})
        return out

    # ------------------------------------------------------------------ loop
    writer = MetricWriter(workdir, main)
    total = spec.total_steps if max_steps is None else min(spec.total_steps, max_steps)
    step = int(jax.device_get(state.step))
    last: dict = {}
    t0, seen = time.time(), 0
    bar = tqdm(total=total, initial=step, disable=not (main and progress), dynamic_ncols=True, desc="train")
    lost = None
    # The host never waits for a step, except to read the metrics at a log step or before a
    # checkpoint: the next batches are on the devices while a step runs (DeviceFeed). Several
    # fake CPU devices in one process deadlock in their collectives when steps queue up, so
    # there (and only there) every step is waited for.
    wait_each_step = jax.default_backend() == "cpu" and jax.local_device_count() > 1
    feed = DeviceFeed(it, to_global, cfg.train.device_prefetch, total - step)
    checked = step  # the last step whose loss and gradient norm were read and found finite

    def read(metrics) -> tuple[float, float]:
        """(loss, gradient norm) of the step just run; a non-finite loss, gradient or updated
        parameter stops the run before anything of it is saved (the last good checkpoint is kept)."""
        nonlocal checked
        loss, gnorm, pnorm = (float(v) for v in jax.device_get((metrics["loss"], metrics["grad_norm"],
                                                                 metrics["param_norm"])))
        if not all(math.isfinite(v) for v in (loss, gnorm, pnorm)):
            raise NonFiniteLoss(f"non-finite loss {loss} (gradient norm {gnorm}, parameter norm {pnorm}) at step "
                                f"{step}, all finite at step {checked}; the last good checkpoint in "
                                f"{workdir / 'checkpoints/latest'} is kept")
        checked = step
        return loss, gnorm

    test_delay()  # before the first step
    try:
        with _StopFlag() as stop:
            compiled = False
            while step < total:
                batch = feed.next()
                if not compiled:  # compile first, then hand the compiler's memory back (hostmem)
                    train_step.compile(state, batch, schedule)
                    release_free_memory()
                    compiled = True
                state, metrics = train_step(state, batch, schedule)
                feed.fill()  # the next batches' reading and transfer overlap this step
                if wait_each_step:
                    jax.block_until_ready(metrics["loss"])
                step += 1
                watchdog.progress(f"step {step}")
                seen += cfg.train.batch_size
                epoch_end = step % spec.steps_per_epoch == 0
                if step % cfg.train.log_every_steps == 0 or epoch_end:
                    loss, gnorm = read(metrics)
                    # throughput since the previous log point (the first one includes compiling)
                    now = time.time()
                    rate = seen / max(now - t0, 1e-9)
                    t0, seen = now, 0
                    last = {"loss": loss, "grad_norm": gnorm, "samples_per_s": rate,
                            "epoch": step / spec.steps_per_epoch}
                    for k in ("bev_seg_loss", "depth_loss", "heading_loss"):
                        if k in metrics:
                            last[k] = float(metrics[k])
                    writer.write(step, "train", last)
                    bar.set_postfix(epoch=f"{step / spec.steps_per_epoch:.2f}", loss=f"{loss:.4f}",
                                    sps=f"{rate:.1f}")
                bar.update(1)
                if epoch_end:
                    epoch = step // spec.steps_per_epoch
                    if epoch % cfg.train.val_every_epochs == 0 or step == spec.total_steps:
                        val = validate(state.variables)
                        watchdog.progress(f"validation at step {step}")
                        if val:
                            writer.write(step, "val", val)
                            last.update({f"val_{k}": v for k, v in val.items()})
                            if main:
                                tqdm.write(f"epoch {epoch}: " + ", ".join(f"{k} {v:.4f}" for k, v in val.items()))
                            # the planning loss (the reference's choice), or with planning_weight 0
                            # the auxiliary objective that run trains
                            save(step, val_loss=val["loss"] if cfg.train.planning_weight > 0
                                 else losses.objective_of(cfg, val))
                    save(step)
                    t0 = time.time()  # validation and saving are not training throughput
                elif cfg.train.save_every_steps and step % cfg.train.save_every_steps == 0:
                    read(metrics)
                    save(step)
                # A signal may reach only some processes: all stop at the first step any has seen it.
                if agree(stop.raised is not None):
                    why = stop.raised or "a signal to another process"
                    watchdog.stopping = why
                    read(metrics)
                    save(step)
                    ckpts.wait()  # bounded by train.barrier_timeout_s (orbax, the watchdog)
                    watchdog.progress(f"saved checkpoint {step} after {why}")
                    if main or stop.raised:
                        tqdm.write(f"{why}: saved step {step} to {workdir / 'checkpoints/latest'}; exiting")
                    break
            if step >= total:
                if checked != step:
                    read(metrics)
                save(step)
    except Exception as e:
        if multi and not isinstance(e, (NonFiniteLoss, PeerLost)) and is_peer_error(e):
            lost = e
            raise PeerLost(watchdog.lost(e)) from None
        raise
    finally:
        bar.close()
        if lost is None:  # a save in flight waits for the lost process: leave it unfinished
            ckpts.wait()
            ckpts.close()
        writer.close()
        it.close()
    watchdog.progress(f"finished at step {step} with its checkpoint saved")
    last["step"] = step
    last["total_steps"] = total
    return last
