"""XLA settings of the test session, shared by the test process and the subprocesses it starts.

The tests compile far more than they run: a tiny training run compiles its train step in about a
minute and then takes a few dozen steps. At LLVM's optimisation level 1 instead of XLA:CPU's
default 2 the tiny config's train step compiled 31% faster (83 -> 57 s) and ran 0.16 -> 0.21 s a
step (`benchmarks/bench_train.py --config configs/tiny.yaml --batch 8`, 2-core AMD EPYC), so
every test that runs fewer than about 500 steps of it is faster. Users' runs keep the default.
"""

import os

OPT_FLAGS = "--xla_backend_optimization_level=1"


def flags_with_devices(n: int) -> str:
    """XLA_FLAGS for a process with `n` CPU devices, at the test session's optimisation level."""
    return f"{OPT_FLAGS} --xla_force_host_platform_device_count={n}"


def install() -> None:
    """Put the test session's flags in front of whatever XLA_FLAGS the environment has."""
    os.environ["XLA_FLAGS"] = f"{OPT_FLAGS} {os.environ.get('XLA_FLAGS', '')}".strip()
