"""Multi-process start-up through JAX's own runtime (`jax.distributed`).

Explicit: coordinator HOST:PORT, process count and id (any launcher). Auto: on TPU pods and
SLURM, `jax.distributed.initialize()` reads the environment. On CPU, cross-process collectives
go through gloo.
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
