"""Two real JAX processes on 127.0.0.1 (gloo collectives) train like one process.

Every wait is bounded: a hung peer fails the test, and the launcher SIGKILLs its own workers by
pid (JAX catches SIGTERM).
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jparking.train.checkpoint import load_for_inference

REPO = Path(__file__).resolve().parents[2]
SETS = ["data.num_workers=0", "train.batch_size=4", "train.epochs=1", "train.log_every_steps=1",
        "train.schedule=constant", "train.learning_rate=3e-3", "train.optimizer=sgd",
        "train.val_greedy_samples=2"]
TIMEOUT = 420


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmd(workdir, data, max_steps, extra=()):
    cmd = [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs/tiny.yaml"),
           "--workdir", str(workdir), "--data", str(data), "--max-steps", str(max_steps), *extra]
    for s in SETS:
        cmd += ["--set", s]
    return cmd


def _env():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    return env


def _run_two(workdir, data, max_steps):
    port = _free_port()
    # Output goes to files, not pipes: waiting on one process while the other fills its pipe
    # would stall that one inside a collective, and with it both.
    logs = [workdir.parent / f"{workdir.name}-to-step{max_steps}-process{k}.log" for k in range(2)]
    procs = []
    try:
        for k, log in enumerate(logs):
            with log.open("w") as f:
                procs.append(subprocess.Popen(
                    _cmd(workdir, data, max_steps, ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                                    "--process-id", str(k)]),
                    stdout=f, stderr=subprocess.STDOUT, env=_env(), cwd=REPO))
        for p in procs:
            p.wait(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        pytest.fail("a training process hung past the time-out")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()  # SIGKILL by pid
                p.wait(timeout=30)
    outs = [log.read_text(errors="replace") for log in logs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]
    return outs


def _run_one(workdir, data, max_steps):
    r = subprocess.run(_cmd(workdir, data, max_steps), capture_output=True, text=True, timeout=TIMEOUT,
                       env=_env(), cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]


# SGD, not Adam: Adam normalises near-zero gradients (e.g. of biases before a BatchNorm), so the
# float rounding of a different reduction order becomes steps of the learning rate's size.
# rtol 1e-4: with jax 0.12.1 a BatchNorm running variance of 8.16 came out 1.7e-5 apart (relative)
# after five steps, rounding of the two-process reduction; per-process instead of global batch
# statistics would be off by far more (the two halves of a batch have different moments).
TOL = dict(atol=1e-5, rtol=1e-4)


def _params(workdir):
    return jax.tree.leaves(load_for_inference(workdir, "latest")[1])


@pytest.mark.slow
def test_two_processes_match_one(tmp_path, small_dataset):
    _run_two(tmp_path / "two", small_dataset, 3)
    _run_one(tmp_path / "one", small_dataset, 3)
    for a, b in zip(_params(tmp_path / "two"), _params(tmp_path / "one")):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), **TOL)
    # Both continue from the checkpoint; so does the single process: still equal.
    outs = _run_two(tmp_path / "two", small_dataset, 5)
    assert any("resumed from" in o for o in outs)
    _run_one(tmp_path / "one", small_dataset, 5)
    for a, b in zip(_params(tmp_path / "two"), _params(tmp_path / "one")):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), **TOL)
