"""Multi-process start-up through JAX's own runtime (`jax.distributed`), and the bounds on
every wait for another process.

Explicit: coordinator HOST:PORT, process count and id (any launcher). Auto: on TPU pods and
SLURM, `jax.distributed.initialize()` reads the environment. On CPU, cross-process collectives
go through gloo, and the persistent compilation cache is switched off: JAX writes it from
process 0 only and keys CPU entries by the device assignment, so every other process compiles
anyway while process 0 waits for it, and with jax 0.12.1 a process 0 that loaded its train step
from the cache while process 1 compiled its own hung in their first all-reduce (both waiting in
gloo to receive; tests/train/test_multihost.py's resumed run, 2026-12-14). Every process then
compiles its own program; the others had to anyway, so on separate hosts it costs no wall time.

Waiting for the others (docs/multihost.md): processes meet in the collectives of every step
and of validation, and in orbax's checkpoint barriers. A peer that died shows up at the next
collective at once (gloo: connection closed), which `PeerLost` reports; one that hangs, or any
wait longer than `train.barrier_timeout_s`, is ended by `Watchdog` with one line saying what
this process did last and which checkpoint to resume from. JAX's own heartbeat and shutdown
time-outs are set longer than that bound, so its runtime never aborts a process before the
watchdog has said why.

`JPARKING_TEST_DELAY_S` (tests only): a process that has it set sleeps that many seconds
before its first step, before each validation and before each checkpoint save (`test_delay`),
so tests can make one process lag the others; `JPARKING_TEST_GENERATE_DELAY_S` the same before
it writes its share of a synthetic dataset.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from pathlib import Path

import jax

# JAX's runtime gives up on a silent peer (heartbeat) or a late one at exit (shutdown barrier)
# by aborting the process from C++; those limits are this much past the watchdog's.
_RUNTIME_MARGIN_S = 120


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None,
               *, auto: bool = False, timeout_s: int = 1200) -> None:
    """Join the multi-process run; `timeout_s` (train.barrier_timeout_s) bounds the wait for the
    other processes to connect, and JAX's heartbeat and shutdown limits lie `_RUNTIME_MARGIN_S`
    beyond it."""
    if coordinator is None and not auto:
        return
    # Only affects the CPU backend; must be set before any backend starts.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    limits = dict(initialization_timeout=timeout_s, heartbeat_timeout_seconds=timeout_s + _RUNTIME_MARGIN_S,
                  shutdown_timeout_seconds=timeout_s + _RUNTIME_MARGIN_S)
    if coordinator is None:
        jax.distributed.initialize(**limits)
    else:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, **limits)
    if jax.process_count() > 1 and jax.default_backend() == "cpu":
        jax.config.update("jax_enable_compilation_cache", False)


def test_delay(variable: str = "JPARKING_TEST_DELAY_S") -> None:
    """Sleep `variable` seconds when that environment variable is set (tests make one process
    lag this way)."""
    delay = os.environ.get(variable)
    if delay:
        time.sleep(float(delay))


class PeerLost(RuntimeError):
    """Another process of a multi-process run stopped taking part (it died or was killed)."""


class BarrierTimeout(PeerLost):
    """Another process did not reach a `barrier` within its time-out (it is late, hung or gone)."""


def barrier(name: str, timeout_s: float, waiting_for: str) -> None:
    """Wait until every process has reached `name`, at most `timeout_s` seconds; a no-op for one
    process. The wait goes through JAX's coordination service, not a collective: a cross-process
    collective on CPU sets up gloo on first use and gives up after 30 s, however long the run's
    time-outs are. `waiting_for` says in the error what the late process was doing."""
    if jax.process_count() == 1:
        return
    from orbax.checkpoint import multihost

    try:
        multihost.get_barrier_sync_fn()(key=name, timeout_ms=int(timeout_s * 1000))
    except Exception as e:  # jax's runtime error: DEADLINE_EXCEEDED
        if "DEADLINE_EXCEEDED" not in str(e):
            raise
        raise BarrierTimeout(f"process {jax.process_index()}: waited {timeout_s:g} s (train.barrier_timeout_s) "
                             f"at '{name}' for {waiting_for}") from None


def is_peer_error(e: BaseException) -> bool:
    """Whether `e` is a collective or barrier failing because another process is gone."""
    text = str(e)
    return any(s in text for s in ("Connection closed", "Connection reset", "Gloo", "DEADLINE_EXCEEDED",
                                   "UNAVAILABLE"))


def complete_checkpoint(root: Path) -> Path | None:
    """The newest finished step directory under `root` (orbax renames a step's temporary folder
    to its bare number only once every process has written its part), or None."""
    steps = [int(p.name) for p in root.iterdir() if p.name.isdigit()] if root.is_dir() else []
    return root / str(max(steps)) if steps else None


def exit_now(message: str, code: int) -> None:
    """Print one line and end this process at once: JAX's exit handler would wait for the other
    processes at its shutdown barrier, and abort there when one is gone."""
    sys.stdout.flush()
    sys.stderr.write(message.rstrip() + "\n")
    sys.stderr.flush()
    os._exit(code)


class Watchdog:
    """Ends this process with one clear line when it has waited `timeout_s` without progress.

    The loop calls `progress(what)` after each thing it finishes (a step, a validation batch, a
    save); `what` is quoted in the message with the checkpoint a restart resumes from. Only
    multi-process runs start the thread: a single process has nobody to wait for.
    """

    def __init__(self, timeout_s: float, checkpoints: Path, enabled: bool):
        self.timeout_s = timeout_s
        self.checkpoints = checkpoints
        self.what = "started"
        self.beat = time.monotonic()
        self.stopping: str | None = None  # set when a signal asked to save and exit
        self.busy = False  # within `working`: not waiting for anybody
        self._done = threading.Event()
        if enabled:
            threading.Thread(target=self._run, name="jparking-watchdog", daemon=True).start()

    def progress(self, what: str) -> None:
        self.what, self.beat = what, time.monotonic()

    @contextlib.contextmanager
    def working(self, what: str):
        """No time-out while this process does work of its own that may take long (compiling,
        initialising the model); the wait starts anew when it ends."""
        self.progress(what)
        self.busy = True
        try:
            yield
        finally:
            self.busy = False
            self.progress(f"{what}: done")

    def resume_hint(self) -> str:
        ckpt = complete_checkpoint(self.checkpoints)
        return (f"restart every process to resume from {ckpt}" if ckpt is not None
                else f"no complete checkpoint in {self.checkpoints} yet; a restart begins anew")

    def lost(self, error: BaseException | None = None) -> str:
        """The one line that reports the loss of another process."""
        k, n = jax.process_index(), jax.process_count()
        who = f"process {1 - k}" if n == 2 else f"another of the {n} processes"
        why = f" ({str(error).splitlines()[0][:200]})" if error is not None else ""
        return (f"process {k}: lost {who} after '{self.what}'{why}; exiting; {self.resume_hint()}")

    def close(self) -> None:
        self._done.set()

    def _run(self) -> None:
        while not self._done.wait(min(5.0, self.timeout_s / 10)):
            waited = time.monotonic() - self.beat
            if waited <= self.timeout_s or self.busy:
                continue
            k = jax.process_index()
            if self.stopping:
                exit_now(f"process {k}: {self.stopping}: gave up saving after {waited:.0f} s waiting for the "
                         f"other processes (train.barrier_timeout_s {self.timeout_s:g}) after '{self.what}'; "
                         f"{self.resume_hint()}", 3)
            exit_now(f"process {k}: no progress for {waited:.0f} s (train.barrier_timeout_s "
                     f"{self.timeout_s:g}) after '{self.what}': another process is hung or gone; exiting; "
                     f"{self.resume_hint()}", 3)


class CompiledTogether:
    """A jitted function that compiles on each first call with new argument shapes, with the
    watchdog paused (compiling is this process's own work, not a wait for another), and in a
    multi-process run then meets the other processes at a `barrier` before running.

    Hosts compile at different speeds (a loaded CPU, a slower host). The slower one's compile
    therefore never counts towards `train.barrier_timeout_s` on its own side, and the faster
    one waits for it at the coordination service, bounded by that time-out and reported by what
    it waited for, instead of inside the first collective. `lower(...).compile()` fills the cache
    the call then uses. Every process calls the function with the same shapes in the same order,
    so the barriers' names agree. One process: a plain call (`compile` still compiles ahead).
    `shapes` (default: a new set) holds the shapes already compiled for: a jitted function reused
    by several runs of one process passes the same set to each, so that none compiles or meets
    the others twice."""

    def __init__(self, fn, what: str, timeout_s: float, watchdog: Watchdog, shapes: set | None = None):
        self.fn, self.what, self.timeout_s, self.watchdog = fn, what, timeout_s, watchdog
        self._shapes: set = set() if shapes is None else shapes

    def __call__(self, *args):
        if jax.process_count() > 1:
            self.compile(*args)
        return self.fn(*args)

    def compile(self, *args) -> None:
        """Compile for `args`' shapes unless done, and (multi-process) meet the others after."""
        key = tuple((getattr(x, "shape", None), str(getattr(x, "dtype", type(x)))) for x in jax.tree.leaves(args))
        if key in self._shapes:
            return
        with self.watchdog.working(f"compiling {self.what}"):
            self.fn.lower(*args).compile()
        self._shapes.add(key)
        barrier(f"jparking: {self.what} compiled ({len(self._shapes)})", self.timeout_s,
                f"the other processes to compile {self.what}")
