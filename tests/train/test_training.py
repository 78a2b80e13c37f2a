"""Training: loss falls, exact resume after SIGKILL, 1 vs 4 devices, clear errors, the
parameters' moving average.

Real orbax files, real grain iterators, real subprocesses.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from jparking.config import load_config
from jparking.train.checkpoint import load_for_inference, resolve_checkpoint
from jparking.train.optim import make_schedule, schedule_values
from jparking.train.state import TrainState, update_ema

from tests._datasets import write_small_dataset
from tests._xla import flags_with_devices

REPO = Path(__file__).resolve().parents[2]
TINY = str(REPO / "configs" / "tiny.yaml")
# Same hyper-parameters in every test, so that the compiled steps are shared through the
# persistent compilation cache (the schedule's kind is a constant of the program; its numbers,
# the learning rate among them, are arguments).
FAST = ["data.num_workers=0", "train.val_greedy_samples=4", "train.log_every_steps=1",
        "train.schedule=constant", "train.learning_rate=3e-3"]


def _train(workdir, data, *sets, env=None, max_steps=None, timeout=600, check=True, flags=()):
    cmd = [sys.executable, str(REPO / "train.py"), "--config", TINY, "--workdir", str(workdir), "--data", str(data),
           *flags]
    for s in (*FAST, *sets):
        cmd += ["--set", s]
    if max_steps:
        cmd += ["--max-steps", str(max_steps)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def _records(workdir, kind="train"):
    lines = (Path(workdir) / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_cosine_schedule_is_stepped_per_epoch():
    cfg = load_config(TINY, ["train.epochs=4", "train.learning_rate=1.0"]).train
    sched = make_schedule(cfg, steps_per_epoch=10)
    lrs = [float(sched(s)) for s in (0, 9, 10, 19, 20, 30)]
    assert lrs[0] == lrs[1] == 1.0
    np.testing.assert_allclose(lrs[2:], [0.5 * (1 + np.cos(np.pi * e / 4)) for e in (1, 1, 2, 3)], rtol=1e-6)


def test_schedule_numbers_as_arrays_match_optax():
    """The schedules built from traced numbers (as the train step builds them) against optax's
    own schedules and the concrete numbers."""
    import optax

    cfg = load_config(TINY, ["train.epochs=3", "train.learning_rate=0.2", "train.schedule=cosine_step",
                             "train.warmup_steps=5"]).train
    steps = jnp.arange(0, 40)
    values = schedule_values(cfg, 10)
    traced = jax.jit(lambda v: jax.vmap(make_schedule(cfg, values=v))(steps))(values)
    ref = optax.join_schedules([optax.linear_schedule(0.0, 0.2, 5), optax.cosine_decay_schedule(0.2, 30)], [5])
    # optax raises its cosine factor to the power 1.0 (float rounding: ~3e-6 relative near the end)
    np.testing.assert_allclose(traced, [ref(int(s)) for s in steps], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(traced, jax.vmap(make_schedule(cfg, 10))(steps), rtol=1e-6)
    per_epoch = load_config(TINY, ["train.epochs=4", "train.learning_rate=1.0"]).train
    traced = jax.jit(lambda v: jax.vmap(make_schedule(per_epoch, values=v))(steps))(schedule_values(per_epoch, 10))
    np.testing.assert_allclose(traced, 0.5 * (1 + np.cos(np.pi * (np.arange(40) // 10) / 4)), rtol=1e-6, atol=1e-7)


def test_runs_share_the_train_step_and_keep_their_own_rate(tmp_path, small_dataset):
    """Runs that differ only in data, epochs, learning rate and training seed run one compiled
    train step (a closed-loop learning round's fine-tuning after behaviour cloning, another
    training of the recipe), each with its own rate:
    one SGD step from the same parameters and batch (momentum 0, so the update is −lr·(g + wd·θ))
    moves the parameters in proportion to the learning rate."""
    from jparking.train import trainer

    sets = ["data.num_workers=0", "train.optimizer=sgd", "train.schedule=constant"]
    base = load_config(TINY, sets + ["train.learning_rate=1e-3"])
    trainer.train_and_evaluate(base, tmp_path / "start", str(small_dataset), max_steps=1, progress=False)
    start = resolve_checkpoint(tmp_path / "start", "latest")
    runs = {}
    for name, lr, epochs in (("a", 1e-3, 2), ("b", 4e-3, 5)):
        cfg = load_config(TINY, sets + [f"train.learning_rate={lr}", f"train.epochs={epochs}"])
        trainer.train_and_evaluate(cfg, tmp_path / name, str(small_dataset), max_steps=1, init_from=start,
                                   progress=False)
        runs[name] = load_for_inference(tmp_path / name, "latest")[1]["params"]
    # another training seed (a fresh network): the same compiled step, other weights
    seeded = load_config(TINY, sets + ["train.learning_rate=1e-3", "train.seed=7"])
    trainer.train_and_evaluate(seeded, tmp_path / "c", str(small_dataset), max_steps=1, progress=False)
    w = [np.asarray(load_for_inference(tmp_path / r, "latest")[1]["params"]["trajectory_decoder"]["output"]["kernel"])
         for r in ("start", "c")]
    assert not np.allclose(w[0], w[1])
    programs = [p for key, p in trainer._PROGRAMS.items() if key[0].train.optimizer == "sgd"]
    assert len(programs) == 1 and programs[0].train_step._cache_size() == 1
    theta = [np.asarray(t, np.float64) for t in jax.tree.leaves(load_for_inference(tmp_path / "start", "latest")[1]["params"])]
    a, b = ([np.asarray(r, np.float64) - t for r, t in zip(jax.tree.leaves(runs[k]), theta)] for k in "ab")
    eps = float(np.finfo(np.float32).eps)
    # each float32 parameter is rounded once after its update: |error| <= eps·|θ| per run
    bound = [5 * eps * np.abs(t) + 1e-5 * np.abs(d) + 1e-12 for t, d in zip(theta, b)]
    for da, db, bd in zip(a, b, bound):
        assert np.all(np.abs(db - 4.0 * da) <= bd)
    # and the rates differ where it shows: b's own rate, not a's, moved it
    assert sum(int(np.sum(3 * np.abs(da) > 2 * bd)) for da, bd in zip(a, bound)) > 1000


def test_loss_falls_and_checkpoints(tmp_path, small_dataset):
    wd = tmp_path / "run"
    r = _train(wd, small_dataset, "train.epochs=4", "train.val_every_epochs=2")
    assert "train: 100%" in r.stderr  # the progress bar
    recs = _records(wd)
    first = np.mean([r["loss"] for r in recs[:3]])
    final = np.mean([r["loss"] for r in recs[-3:]])
    assert final < 0.8 * first, (first, final)
    val = _records(wd, "val")
    assert len(val) == 2 and {"loss", "tf_l2", "greedy_l2", "tf_hausdorff", "greedy_fourier"} <= set(val[0])
    assert (wd / "config.yaml").is_file() and list((wd / "tb").iterdir())
    written = load_config(wd / "config.yaml")
    assert written.train.epochs == 4
    # model.kernels "auto" (tiny.yaml's) is resolved once, for this backend, and written so
    assert written.model.kernels == ("cpu" if jax.default_backend() == "cpu" else "xla")
    cfg, variables = load_for_inference(wd, "best")
    assert "params" in variables and "batch_stats" in variables
    # a second start resumes at the end: nothing more to do, and --no-progress shows no bar
    r = _train(wd, small_dataset, "train.epochs=4", "train.val_every_epochs=2", flags=("--no-progress",))
    assert "resumed from" in r.stderr and "train: 100%" not in r.stderr


def test_moving_average_by_hand():
    cfg = load_config(TINY, ["train.ema_decay=0.5"])
    p0, p1, p2 = ({"w": jnp.array(v)} for v in ([1.0, 2.0], [3.0, 0.0], [5.0, 1.0]))
    state = TrainState(step=jnp.zeros((), jnp.int32), params=p0, batch_stats={}, opt_state=(),
                       rng=jax.random.PRNGKey(0), ema=p0)
    e1 = update_ema(cfg, state, p1)  # step 0: d = min(0.5, 1/10) = 0.1
    np.testing.assert_allclose(e1["w"], [0.1 * 1 + 0.9 * 3, 0.1 * 2 + 0.9 * 0], rtol=1e-6)
    state = state.replace(step=jnp.ones((), jnp.int32), params=p1, ema=e1)
    e2 = update_ema(cfg, state, p2)  # step 1: d = min(0.5, 2/11)
    d = 2 / 11
    np.testing.assert_allclose(e2["w"], [d * 2.8 + (1 - d) * 5, d * 0.2 + (1 - d) * 1], rtol=1e-6)
    late = update_ema(cfg, state.replace(step=jnp.array(20, jnp.int32)), p2)  # (21/30) > 0.5: d = 0.5
    np.testing.assert_allclose(late["w"], [0.5 * 2.8 + 0.5 * 5, 0.5 * 0.2 + 0.5 * 1], rtol=1e-6)
    # what a checkpoint holds: the average as the variables, the raw parameters in the train part
    back = TrainState.from_parts(state.variables, state.train_part())
    assert back.variables["params"] is e1 and back.params is p1 and back.ema is e1
    plain = state.replace(ema=None)
    assert plain.variables["params"] is p1 and "params" not in plain.train_part()
    assert update_ema(cfg, plain, p2) is None and TrainState.from_parts(plain.variables, plain.train_part()).ema is None


def _average_and_raw(workdir):
    """(the saved variables' params, the train part's raw params) of the latest checkpoint."""
    step_dir = resolve_checkpoint(workdir, "latest")
    ckptr = ocp.StandardCheckpointer()
    try:
        raw = ckptr.restore(step_dir / "train")["params"]
    finally:
        ckptr.close()
    return load_for_inference(workdir, "latest")[1]["params"], raw


def _final_params(workdir):
    _, variables = load_for_inference(workdir, "latest")
    return jax.tree.leaves(variables)


@pytest.mark.slow
def test_sigkill_resume_is_exact(tmp_path, small_dataset):
    sets = ("train.epochs=2", "train.save_every_steps=3", "train.val_every_epochs=2")
    ref = tmp_path / "ref"
    _train(ref, small_dataset, *sets)
    # The same run, killed with SIGKILL after its first checkpoints, then restarted.
    wd = tmp_path / "killed"
    cmd = [sys.executable, str(REPO / "train.py"), "--config", TINY, "--workdir", str(wd), "--data", str(small_dataset)]
    for s in (*FAST, *sets):
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    deadline = time.time() + 300
    latest = wd / "checkpoints" / "latest"
    try:
        while time.time() < deadline:
            done = [p for p in latest.glob("*") if p.name.isdigit()] if latest.is_dir() else []
            if any(int(p.name) >= 6 for p in done):
                break
            if proc.poll() is not None:
                pytest.fail("training finished before it could be killed")
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    steps = _records(wd)[-1]["step"]
    total = 2 * (47 // 4)
    assert steps < total, "the kill came too late to test a resume"
    r = _train(wd, small_dataset, *sets)
    assert "resumed from" in r.stderr
    for a, b in zip(_final_params(ref), _final_params(wd)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_four_devices_match_one(tmp_path, small_dataset):
    losses = {}
    for n in (1, 4):
        env = dict(os.environ, XLA_FLAGS=flags_with_devices(n))
        wd = tmp_path / f"dev{n}"
        _train(wd, small_dataset, "train.epochs=1", env=env, max_steps=1)
        losses[n] = _records(wd)[0]["loss"]
        # "auto" kernels: XLA's own with several CPU devices in the process (jparking/kernels)
        assert load_config(wd / "config.yaml").model.kernels == ("cpu" if n == 1 and jax.default_backend() == "cpu" else "xla")
    assert abs(losses[1] - losses[4]) <= 1e-5, losses


def test_bad_flags_and_configs(tmp_path, small_dataset):
    r = _train(tmp_path / "a", small_dataset, "train.batch_size=0", check=False)
    assert r.returncode == 2 and "train.batch_size = 0: expected a positive value" in r.stderr
    r = _train(tmp_path / "b", small_dataset, "train.bogus=1", check=False)
    assert r.returncode == 2 and "unknown key(s) ['bogus']" in r.stderr
    r = _train(tmp_path / "c", tmp_path / "nowhere", "data.source=directory", check=False)
    assert r.returncode == 1 and "no dataset" in r.stderr
    env = dict(os.environ, XLA_FLAGS=flags_with_devices(3))
    r = _train(tmp_path / "d", small_dataset, env=env, check=False)
    assert r.returncode == 1 and "expected a multiple of the 3 devices" in r.stderr
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", TINY, "--workdir", str(tmp_path / "e"),
                        "--coordinator", "127.0.0.1:1234"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "go together" in r.stderr


def test_non_finite_loss_stops_with_step(tmp_path, small_dataset):
    r = _train(tmp_path / "nan", small_dataset, "train.learning_rate=1.0e+30", "train.epochs=3",
               "train.save_every_steps=1", check=False)
    # (a learning rate of 1e30 sends the parameters to infinity after the first update)
    assert r.returncode == 1 and "non-finite loss" in r.stderr and "at step 1," in r.stderr, r.stderr[-1500:]
    # checked before every save: not even the first step's infinite parameters were written
    latest = tmp_path / "nan" / "checkpoints" / "latest"
    saved = [p.name for p in latest.glob("*") if p.name.isdigit()] if latest.is_dir() else []
    assert saved == []


@pytest.mark.slow
def test_sigterm_saves_and_exits_cleanly(tmp_path, small_dataset):
    wd = tmp_path / "term"
    cmd = [sys.executable, str(REPO / "train.py"), "--config", TINY, "--workdir", str(wd), "--data", str(small_dataset)]
    for s in (*FAST, "train.epochs=50"):
        cmd += ["--set", s]
    log = open(tmp_path / "term.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        deadline = time.time() + 400
        metrics = wd / "metrics.jsonl"
        while time.time() < deadline and not (metrics.is_file() and len(metrics.read_text().splitlines()) >= 3):
            assert proc.poll() is None, "training ended before the signal"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        log.close()
    err = (tmp_path / "term.log").read_text()
    assert proc.returncode == 0, err[-2000:]
    assert "SIGTERM: saved step" in err, err[-2000:]
    step = int(err.split("SIGTERM: saved step ")[1].split()[0])
    assert (wd / "checkpoints" / "latest" / str(step)).is_dir()
    assert step < 50 * (47 // 4)


TINY_GRID = ((-10.0, 10.0, 0.4), (-10.0, 10.0, 0.4))  # configs/tiny.yaml's BEV grid
# Every option that changes the train step, the moving average last; two tests train with these
# (one compile of the step through the persistent cache).
HEADS = ("model.bev_seg_head=true", "train.bev_seg_weight=1.0", "train.epochs=1", "data.frame_step=3",
         "train.token_input_noise=2", "train.token_label_sigma=3", "model.heading_head=true",
         "train.heading_weight=0.5", "model.use_depth_distribution=true", "train.depth_weight=0.5",
         "train.ema_decay=0.5")


def test_bev_seg_head_and_moving_average_train_resume_and_validate(tmp_path):
    """One run with the options that change the train step, so that one compile covers them: the
    auxiliary BEV head, the token loss's input noise and soft labels, the heading head, the depth
    loss and the parameters' moving average.

    The average: after step 1 it is 0.1 * the initial parameters + 0.9 * the raw ones, and a
    resumed step 2 averages with d = 2/11 from there; the checkpoint holds the average as its
    variables and the raw parameters in its train part; the workdir with the average turned off
    is a clear error. Then the epoch ends: a finite BEV, heading and depth loss in the train
    metrics, the heads' parameters off their initial values, and validation reports the BEV
    accuracy and IoUs, the plain cross-entropy, the heading's angle error and the depth scores,
    and draws bev_seg.png and depth.png. (Labels are random here: this checks the plumbing, not
    learning.)"""
    from jparking.models import init_variables
    from jparking.train.state import seed_keys

    data = write_small_dataset(tmp_path / "data", bev_bounds=TINY_GRID, depth=True)
    wd = tmp_path / "seg"
    sets = HEADS
    _train(wd, data, *sets, max_steps=1)
    e1, raw1 = _average_and_raw(wd)
    cfg = load_config(TINY, [*FAST, *sets])
    p0 = jax.jit(lambda: init_variables(cfg, seed_keys(cfg)[0], batch_size=1))()["params"]
    moved = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(raw1), jax.tree.leaves(p0))]
    assert max(moved) > 1e-3  # the step moved the raw parameters, so the check below can tell
    for e, r, p in zip(*(jax.tree.leaves(t) for t in (e1, raw1, p0)), strict=True):  # step 0: d = 0.1
        np.testing.assert_allclose(np.asarray(e), 0.1 * np.asarray(p) + 0.9 * np.asarray(r), rtol=1e-5, atol=1e-6)
    r = _train(wd, data, *sets, max_steps=2)
    assert "resumed from" in r.stderr
    e2, raw2 = _average_and_raw(wd)
    d = 2 / 11  # step 1
    for a, b, c in zip(*(jax.tree.leaves(t) for t in (e2, e1, raw2)), strict=True):
        np.testing.assert_allclose(np.asarray(a), d * np.asarray(b) + (1 - d) * np.asarray(c), rtol=1e-5, atol=1e-6)
    # the same workdir with the average turned off no longer matches its checkpoint: a clear error
    r = _train(wd, data, *sets[:-1], max_steps=3, check=False)
    assert r.returncode != 0 and "train.ema_decay" in r.stderr and "checkpoints/latest" in r.stderr, r.stderr[-2000:]

    _train(wd, data, *sets)  # to the end of the epoch, with its validation
    train = _records(wd)
    assert [t["step"] for t in train] == [1, 2, 3, 4]  # frames 0, 3, 6, ... of tasks of 20, 15, 12 frames
    assert all(np.isfinite(r["bev_seg_loss"]) and r["bev_seg_loss"] > 0 for r in train)
    assert all(np.isfinite(r["heading_loss"]) and r["heading_loss"] > 0 for r in train)
    assert all(np.isfinite(r["depth_loss"]) and r["depth_loss"] > 0 for r in train)
    assert all(np.isfinite(r["loss"]) and r["loss"] > r["bev_seg_loss"] + 0.5 * (r["heading_loss"] + r["depth_loss"])
               for r in train)
    params = load_for_inference(wd, "latest")[1]["params"]  # the average
    assert np.all(np.asarray(params["heading_head"]["fc2"]["bias"]) != 0.0)  # starts at 0; the loss moved it
    head = params["bev_seg_head"]
    # BatchNorm starts at scale 1, bias 0 and the last conv's bias at 0: the BEV loss moved them
    assert np.all(np.asarray(head["bn1"]["scale"]) != 1.0) and np.all(np.asarray(head["bn1"]["bias"]) != 0.0)
    assert np.all(np.asarray(head["conv2"]["bias"]) != 0.0)
    (val,) = _records(wd, "val")
    assert {"loss", "bev_seg_loss", "bev_acc", "bev_iou_occupied", "bev_iou_target", "greedy_l2", "heading_loss",
            "heading_error_deg", "depth_loss", "depth_within_1bin"} <= set(val)
    assert val["depth_loss"] > 0 and 0.0 <= val["depth_within_1bin"] <= 1.0
    assert 0.0 <= val["heading_error_deg"] <= 180.0 and val["heading_loss"] > 0.0
    assert all(0.0 < val[k] < 1.0 for k in ("bev_acc", "bev_iou_occupied", "bev_iou_target"))
    picture = wd / "bev_seg.png"
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cv2.imread(str(picture)).shape[0] >= 4 * 200  # the four val samples, a row each
    assert (wd / "depth.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_camera_pretraining_then_a_warm_started_planner(tmp_path):
    """A run of the depth loss alone (planning_weight 0): its best checkpoint's validation
    figure is depth_weight × the validation depth loss (the objective it trains), not the token
    loss that validation reports beside it. Then `train.init_from` that run: a network with the
    BEV and heading heads it lacks takes every other array from its best checkpoint and keeps the
    heads' fresh; with init_from_modules only those modules' arrays are taken; a network of other
    shapes is an error naming the array; a training run so started logs what it took and trains
    (the heads' test's network, so that its compiled programs are shared)."""
    from jparking.errors import UserError
    from jparking.models import init_variables
    from jparking.train.checkpoint import restore_matching
    from jparking.train.losses import objective_of
    from jparking.train.state import seed_keys

    data = write_small_dataset(tmp_path / "data", bev_bounds=TINY_GRID, depth=True)
    wd = tmp_path / "depth_only"
    sets = ("train.planning_weight=0", "model.use_depth_distribution=true", "train.depth_weight=0.5",
            "train.epochs=1", "data.frame_step=3")
    _train(wd, data, *sets)
    cfg = load_config(wd / "config.yaml")
    val = {r["step"]: r for r in _records(wd, "val")}
    assert len(val) == 1
    for step, rec in val.items():
        meta = json.loads((wd / "checkpoints" / "best" / str(step) / "meta" / "metadata").read_text())
        assert meta["val_loss"] == pytest.approx(0.5 * rec["depth_loss"], rel=1e-6)
        assert meta["val_loss"] == pytest.approx(objective_of(cfg, rec), rel=1e-6)
        assert abs(meta["val_loss"] - rec["loss"]) > 1e-3

    _, pretrained = load_for_inference(wd, "best")
    planner = load_config(TINY, [*FAST, *HEADS])  # the heads' test's network: its compiled step
    fresh = jax.jit(lambda: init_variables(planner, seed_keys(planner)[0], batch_size=1))()
    merged, taken, kept = restore_matching(wd, fresh)
    assert {n.split("]")[1] for n in kept} == {"['bev_seg_head'", "['heading_head'"}, kept
    flat = lambda t: {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(t)[0]}
    got, want, init = flat(merged), flat(pretrained), flat(fresh)
    assert set(taken) == set(want) and len(taken) + len(kept) == len(got)
    all_taken = len(taken)
    for n in taken:
        np.testing.assert_array_equal(got[n], want[n])
    for n in kept:
        np.testing.assert_array_equal(got[n], init[n])
    # the camera path alone: every other array keeps its fresh value (a planning_weight-0 run's
    # untrained modules have decayed towards 0 and are not what a planner should start from)
    merged, taken, kept = restore_matching(wd, fresh, ("lss_bev_model", "image_res_encoder"))
    got = flat(merged)
    assert taken and all(n.split("]")[1] in ("['lss_bev_model'", "['image_res_encoder'") for n in taken)
    assert any("trajectory_decoder" in n for n in kept) and len(taken) + len(kept) == len(got)
    for n in got:
        np.testing.assert_array_equal(got[n], want[n] if n in taken else init[n])
    with pytest.raises(UserError, match="train.init_from_modules: \\['camera'\\] not modules"):
        restore_matching(wd, fresh, ("camera",))
    other = load_config(TINY, [*FAST, *sets[1:3], "model.bev_channels=8"])
    with pytest.raises(UserError, match=r"train.init_from .* has shape"):
        restore_matching(wd, jax.jit(lambda: init_variables(other, seed_keys(other)[0], batch_size=1))())
    r = _train(tmp_path / "planner", data, *HEADS, f"train.init_from={wd}", max_steps=1)
    assert f"initialised {all_taken} of {len(got)} arrays from train.init_from {wd}; kept fresh: bev_seg_head, " \
        "heading_head\n" in r.stderr, r.stderr[-2000:]
