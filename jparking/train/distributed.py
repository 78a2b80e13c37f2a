"""Multi-process start-up through JAX's own runtime (`jax.distributed`).

Explicit: coordinator HOST:PORT, process count and id (any launcher). Auto: on TPU pods and
SLURM, `jax.distributed.initialize()` reads the environment. On CPU, cross-process collectives
go through gloo, and the persistent compilation cache is switched off: JAX writes it from
process 0 only and keys CPU entries by the device assignment, so every other process compiles
anyway while process 0 waits for it, and with jax 0.12.1 a process 0 that loaded its train step
from the cache while process 1 compiled its own hung in their first all-reduce (both waiting in
gloo to receive; tests/train/test_multihost.py's resumed run, 2026-12-14). Every process then
compiles its own program; the others had to anyway, so on separate hosts it costs no wall time.
"""

from __future__ import annotations

import jax


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None,
               *, auto: bool = False, timeout_s: int = 120) -> None:
    if coordinator is None and not auto:
        return
    # Only affects the CPU backend; must be set before any backend starts.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is None:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=timeout_s)
    if jax.process_count() > 1 and jax.default_backend() == "cpu":
        jax.config.update("jax_enable_compilation_cache", False)
