"""Keep the host allocator's freed memory in the process, so jitted CPU steps stop page-faulting.

XLA:CPU allocates each execution's temporary buffer afresh (B4 training step at batch 1: one
1.8 GB block) and frees it when the step ends. glibc serves a block that large with `mmap` and
returns it with `munmap`, so every step the kernel maps and zeroes 1.8 GB again: ≈ 470,000 page
faults and ≈ 0.4 s of a 3.3 s step on 2 cores (benchmarks/README.md). Allocations made by
XLA's worker threads come from per-thread arenas, which hand any large block to `mmap` whatever
`M_MMAP_MAX` says.

`keep_freed_memory()` sets, through `mallopt(3)`: one arena (M_ARENA_MAX 1), no `mmap` for
allocations (M_MMAP_MAX 0) and no trimming of the heap top (M_TRIM_THRESHOLD −1). The heap then
grows to the peak once and is reused by every later step. The cost: the process keeps its peak
footprint until it exits. Measured on one compiled step and resident batches
(benchmarks/README.md): 13–16% off CPU training steps at B4 batch 1 and at quickstart/tiny
batch 16, but B4 steps at batch 4 were 2–14% slower with it (cause not found).

The heap then also keeps what the compiler freed (≈ 3 GB while compiling the B4 training step),
and a step's scratch buffer would be added on top of it: the training loop (and
benchmarks/bench_train.py) therefore calls `release_free_memory()` once, after compiling the
step and before running it.

**It is off unless asked for** (`JPARKING_HOST_MALLOC=keep`). In a whole run, with the input
pipeline's worker processes and checkpoints beside the steps, kept memory cost time
(benchmarks/README.md item (4)): train.py on a closed-loop round's config ran slower with it in
every back-to-back pair; in the quickstart the round's steps ran 1.5–2× slower than the same
run's behaviour cloning with it and 0.8–1.06× without, and the quickstart, the same training to
the bit, took 28.5 min with it and 24.2 min without (runs a day apart).
The entry points (`jparking-train` or `train.py`, `jparking-evaluate` or `evaluate.py`,
`jparking-quickstart`, our benchmarks, the test session) call `keep_freed_memory()` first
thing, before any thread starts, so that the variable takes effect; it acts only on glibc
(Linux). A library user can call it at the top of a script.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

ENV_VAR = "JPARKING_HOST_MALLOC"
# mallopt(3) parameter numbers (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8

_applied = False


def keep_freed_memory() -> bool:
    """Tune glibc malloc for long-running jitted CPU work; True when the settings were applied.

    Call it before jax starts its thread pools (first thing in a script). Idempotent; a no-op
    off glibc and unless JPARKING_HOST_MALLOC=keep."""
    global _applied
    if _applied:
        return True
    setting = os.environ.get(ENV_VAR, "default").strip().lower()
    if setting not in ("keep", "default"):
        raise ValueError(f"{ENV_VAR}={setting!r}: expected 'default' (the default: glibc's own "
                         f"settings) or 'keep'")
    if setting == "default" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: musl's mallopt does nothing
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = all(mallopt(param, value) == 1
             for param, value in ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, -1)))
    _applied = ok
    return ok


def release_free_memory() -> bool:
    """Give the heap's free pages back to the kernel now (`malloc_trim(0)`); True if glibc did.

    With `keep_freed_memory` the heap never shrinks on its own, so the compiler's working memory
    (≈ 3 GB for the B4 training step) would stay in the process beside the step's buffers and
    add to its peak. The training loop calls this once, after compiling the step and before
    running it; later steps then reuse the step's own freed buffers as before. A no-op off glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
        libc.gnu_get_libc_version
    except (OSError, AttributeError):
        return False
    trim.argtypes = (ctypes.c_size_t,)
    trim.restype = ctypes.c_int
    return trim(0) == 1


def run_command(main) -> int:
    """A long-running command: the host allocator set up before jax starts its threads (as
    JPARKING_HOST_MALLOC asks), then `main()` on the command line; returns its exit status."""
    keep_freed_memory()
    return main()
