"""Two real JAX processes on 127.0.0.1 (gloo collectives) train like one process, also when one
lags the other; when one is killed the other reports it and exits, a restart resumes, and
SIGTERM to one of them stops both at one saved step. With no dataset given they write the
synthetic one together, each its shard, also when one starts its shard late.

Every wait is bounded: a hung peer fails the test, and the launcher SIGKILLs its own workers by
pid (JAX catches SIGTERM).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jparking.train.checkpoint import load_for_inference

REPO = Path(__file__).resolve().parents[2]
# 47 training samples in batches of 8: 5 steps an epoch, so step 5 ends epoch 1 with a validation
# and two saves of the same step (best and latest), where a lagging process used to break orbax.
EPOCH = 5
SETS = ["data.num_workers=0", "train.batch_size=8", "train.epochs=2", "train.log_every_steps=1",
        "train.schedule=constant", "train.learning_rate=3e-3", "train.optimizer=sgd",
        "train.val_greedy_samples=2", "train.barrier_timeout_s=400"]
TIMEOUT = 600
DELAY_S = 5  # process 1 starts its steps, its validation and each save this late
# Nothing from JAX's C++ runtime giving up on a peer
ABORTS = ("Check failed", "Fatal Python error", "terminate called", "detected fatal errors", "Aborted")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmd(workdir, data, max_steps, extra=(), sets=SETS):
    """train.py on the tiny config; `data` None: the synthetic dataset in <workdir>/data."""
    cmd = [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs/tiny.yaml"),
           "--workdir", str(workdir), "--max-steps", str(max_steps), *extra]
    if data is not None:
        cmd += ["--data", str(data)]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    # One CPU device per process, at XLA's default optimisation level: at the test session's level
    # 1 (tests/_xla.py) the two-process gradients came out 2.5e-4 apart (relative norm) from one
    # process's at the first step of epoch 2, ten times this test's tolerance after step 8.
    env.pop("XLA_FLAGS", None)
    return env


def _records(workdir) -> list[dict]:
    """The records process 0 has written to metrics.jsonl so far (none before the file exists)."""
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _steps_logged(workdir, since: float = 0.0) -> int:
    """The last step process 0 has logged at or after time `since`."""
    return max((r["step"] for r in _records(workdir) if r["time"] >= since), default=0)


def _run_two(workdir, data, max_steps, *, delay_s=0, signal_at=None, env=None, env0=None, sets=SETS):
    """Both processes to `max_steps`; process 1 lags by `delay_s`. `signal_at = (ready, sig)`
    sends `sig` to process 1 alone once `ready()` holds; `env` adds to both processes'
    environments, `env0` to process 0's.
    Returns (rcs, outs, t) with `t` the seconds from the signal to process 0's exit."""
    port = _free_port()
    # Output goes to files, not pipes: waiting on one process while the other fills its pipe
    # would stall that one inside a collective, and with it both.
    tag = f"to-step{max_steps}" + (f"-sig{int(signal_at[1])}" if signal_at else "")
    logs = [workdir.parent / f"{workdir.name}-{tag}-process{k}.log" for k in range(2)]
    procs, t_sig = [], None
    try:
        for k, log in enumerate(logs):
            penv = dict(_env(JPARKING_TEST_DELAY_S=str(delay_s)) if k == 1 and delay_s else _env(), **(env or {}))
            if k == 0 and env0:
                penv.update(env0)
            with log.open("w") as f:
                procs.append(subprocess.Popen(
                    _cmd(workdir, data, max_steps, ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                                    "--process-id", str(k)], sets),
                    stdout=f, stderr=subprocess.STDOUT, env=penv, cwd=REPO))
        if signal_at is not None:
            deadline = time.time() + TIMEOUT
            while not signal_at[0]():
                assert time.time() < deadline and procs[0].poll() is None, \
                    "no step to signal at:\n" + "\n".join(log.read_text(errors="replace")[-3000:] for log in logs)
                time.sleep(0.1)
            procs[1].send_signal(signal_at[1])
            t_sig = time.time()
        for p in procs:
            p.wait(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        pytest.fail("a training process hung past the time-out")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()  # SIGKILL by pid
                p.wait(timeout=30)
    t = time.time() - t_sig if t_sig else None
    outs = [log.read_text(errors="replace") for log in logs]
    for out in outs:
        assert not any(a in out for a in ABORTS), out[-3000:]
    return [p.returncode for p in procs], outs, t


def _run_one(workdir, data, max_steps):
    r = subprocess.run(_cmd(workdir, data, max_steps), capture_output=True, text=True, timeout=TIMEOUT,
                       env=_env(), cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]


# SGD, not Adam: Adam normalises near-zero gradients (e.g. of biases before a BatchNorm), so the
# float rounding of a different reduction order becomes steps of the learning rate's size.
# Two processes reduce the batch in another order than one, and the training amplifies that
# rounding: the losses agree to 1e-6 at every step, but the gradients' norms drift 2e-5 -> 3e-3
# apart (relative) over steps 5 -> 8, and elementwise parameter tolerances passed on one CPU and
# failed on another. So the comparison is against how far the compared steps moved the variables:
# per collection, |two - one| <= REL * |one - start| (2-norms over the tree, `start` the variables
# both runs began those steps from). Measured (2-core Xeon, AVX-512): params 1.4e-4 after steps
# 1-5, 1.6e-2 after steps 6-8; batch statistics 4e-7 and 1.3e-4. A real fault - a gradient not
# averaged, per-process batch statistics, another sample order - is of the order of the movement
# itself (ratio ~1); the losses are compared as well.
REL_EPOCH_1, REL_RESUMED = 1e-2, 1e-1
LOSS_RTOL = 1e-5


def _variables(workdir, which="latest"):
    return load_for_inference(workdir, which)[1]


def _initial_variables():
    from jparking.config import load_config
    from jparking.models import init_variables
    from jparking.train.state import seed_keys

    cfg = load_config(REPO / "configs/tiny.yaml", SETS)
    return jax.jit(lambda: init_variables(cfg, seed_keys(cfg)[0], batch_size=1))()


def _distance(a, b) -> float:
    """The 2-norm of a − b over all leaves of two trees of one structure, in float64."""
    return float(np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64) - np.asarray(y, np.float64)))
                             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))))


def _losses(workdir) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in _records(workdir) if "grad_norm" in r}


def _assert_same(two_dir, one_dir, start, rel, which="latest"):
    """Two processes trained like one: the same loss at every step both logged, and variables
    within `rel` of the movement from `start` (see REL_EPOCH_1)."""
    two, one = _variables(two_dir, which), _variables(one_dir, which)
    for col in ("params", "batch_stats"):
        moved, apart = _distance(one[col], start[col]), _distance(two[col], one[col])
        assert moved > 0 and apart <= rel * moved, f"{col}: {apart:.3g} apart after moving {moved:.3g}"
    l2, l1 = _losses(two_dir), _losses(one_dir)
    steps = sorted(set(l2) & set(l1))
    assert steps, (l2, l1)
    np.testing.assert_allclose([l2[s] for s in steps], [l1[s] for s in steps], rtol=LOSS_RTOL)


@pytest.mark.slow
def test_two_processes_match_one(tmp_path, small_dataset):
    two, one = tmp_path / "two", tmp_path / "one"
    latest, best = two / "checkpoints/latest", two / "checkpoints/best"
    # 1. Skew: process 1 lags by DELAY_S before its first step, its validation and each save,
    # through the end of epoch 1 (validation, then best and latest saved at one step); then it
    # is killed mid-run: process 0 says so in one line and exits with status 3 within seconds.
    saved = lambda: _steps_logged(two) > EPOCH and (latest / str(EPOCH)).is_dir() and (best / str(EPOCH)).is_dir()
    rcs, outs, t = _run_two(two, small_dataset, 2 * EPOCH, delay_s=DELAY_S, signal_at=(saved, signal.SIGKILL))
    assert rcs[1] == -signal.SIGKILL and rcs[0] == 3, outs[0][-3000:]
    lines = [line for line in outs[0].splitlines() if line.startswith("process 0: lost process 1")]
    assert len(lines) == 1 and f"resume from {latest.absolute() / str(EPOCH)}" in lines[0], outs[0][-3000:]
    assert t < 60, t
    assert sorted(p.name for p in latest.iterdir()) == [str(EPOCH)]  # complete; nothing half-written
    _run_one(one, small_dataset, EPOCH)
    initial = _initial_variables()
    _assert_same(two, one, initial, REL_EPOCH_1)
    _assert_same(two, one, initial, REL_EPOCH_1, "best")

    # 2. All restarted, process 1 lagging again: they resume from that checkpoint; SIGTERM to
    # process 1 alone stops both at one step, saved; both exit 0, equal to one process.
    start = time.time()
    rcs, outs, _ = _run_two(two, small_dataset, 2 * EPOCH, delay_s=DELAY_S,
                            signal_at=(lambda: _steps_logged(two, start) >= EPOCH + 2, signal.SIGTERM))
    assert rcs == [0, 0], "\n".join(o[-3000:] for o in outs)
    assert "resumed from" in outs[0]
    said = [line for line in outs[0].splitlines() if ": saved step " in line]
    assert len(said) == 1 and said[0].startswith("a signal to another process: saved step "), outs[0][-3000:]
    stop = int(said[0].split("saved step ")[1].split()[0])
    assert f"SIGTERM: saved step {stop} " in outs[1], outs[1][-3000:]
    assert EPOCH + 2 <= stop < 2 * EPOCH and sorted(p.name for p in latest.iterdir()) == [str(stop)]
    _run_one(one, small_dataset, stop)
    _assert_same(two, one, _variables(one, "best"), REL_RESUMED)  # best: still step EPOCH's


# The plain synthetic-data path: no --data, the tiny config's own generator settings (smaller
# renders); XLA settings of the test session, as nothing here is compared with one process.
GEN_SETS = ["sim.train_tasks=2", "sim.val_tasks=1", "sim.render_size=[192,108]", "sim.workers=1",
            "train.val_greedy_samples=2", "train.barrier_timeout_s=400"]
GEN_LAG_S = 35  # past the 30 s after which a first gloo collective gives up


@pytest.mark.slow
def test_two_processes_generate_the_synthetic_dataset_together(tmp_path):
    """Two processes with a synthetic dataset to write: each writes its shard, process 0 lagging
    GEN_LAG_S before its own; they wait for each other, the dataset is the one a single process
    writes, and both train a step."""
    from jparking.config import load_config
    from jparking.sim.bev_map import BevGrid
    from jparking.sim.generate import check_dataset, generate_dataset
    from tests._datasets import digest
    from tests._xla import OPT_FLAGS

    two = tmp_path / "two"
    rcs, outs, _ = _run_two(two, None, 1, sets=GEN_SETS, env={"XLA_FLAGS": OPT_FLAGS},
                            env0={"JPARKING_TEST_GENERATE_DELAY_S": str(GEN_LAG_S)})
    assert rcs == [0, 0], "\n".join(o[-3000:] for o in outs)
    for k, out in enumerate(outs):
        assert f"generating the synthetic dataset in {two / 'data'} (shard {k} of 2)" in out, out[-3000:]
    assert (two / "data" / "GENERATED.json").is_file()
    cfg = load_config(REPO / "configs/tiny.yaml", GEN_SETS)
    assert check_dataset(two / "data", 2, 1, cfg.sim.seed, cfg.sim.scenes) == []
    one = tmp_path / "one"
    generate_dataset(one, 2, 1, cfg.sim.seed, scenes=cfg.sim.scenes, workers=1, sim_cfg=cfg.sim, progress=False,
                     bev_grid=BevGrid.from_model(cfg.model))
    written = digest(two / "data")
    assert written.pop("GENERATED.json") and written == digest(one)
    assert (two / "checkpoints" / "latest" / "1").is_dir()
