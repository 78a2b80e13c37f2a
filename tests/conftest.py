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

keep_freed_memory()  # as the entry points do: jitted steps reuse their buffers

from tests._datasets import write_small_dataset  # noqa: E402


def pytest_collection_modifyitems(config, items):
    """The `slow` tests first, each file's order kept: under `-n 2 --maxschedchunk 1` (the
    README's test command) each worker takes the next test when it is free, so the two share
    the tests of minutes and no such test starts last, with the other worker idle beside it."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def small_dataset(tmp_path) -> Path:
    return write_small_dataset(tmp_path)
