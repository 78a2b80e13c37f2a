"""Shared fixtures: datasets in the reference layout written by the tests themselves."""

import os
from pathlib import Path

import pytest

# A persistent XLA compilation cache shared by the test process and the training subprocesses it
# starts: the same tiny network is compiled once per CI run instead of once per subprocess.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", "/tmp/jparking-test-xla-cache")
os.chdir(Path(__file__).parent.parent)  # configs/ paths are relative to the repository root

from tests import _xla  # noqa: E402

_xla.install()  # before JAX starts its backend; the subprocesses inherit it

from jparking.hostmem import keep_freed_memory  # noqa: E402

keep_freed_memory()  # as the entry points do (JPARKING_HOST_MALLOC; default: glibc's own settings)

from tests._datasets import write_small_dataset  # noqa: E402


def pytest_collection_modifyitems(config, items):
    """The `slow` tests first, each file's order kept. Under `-n 2 --dist worksteal` (the
    README's test command) the first worker's half of the collection starts with them while the
    second runs the short tests of its half and then takes tests from the end of the first's
    queue, each a file's consecutive tests (the functions a file compiles are compiled once per
    worker). Handing out one test at a time instead (`--maxschedchunk 1`) spread the files over
    both workers: 22.7 minutes from a clean clone against 19.4 (2-core Xeon)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def small_dataset(tmp_path) -> Path:
    return write_small_dataset(tmp_path)
