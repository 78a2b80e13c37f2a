"""Fixtures of the interop tests."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from interop_common import jparking_config, oracle  # noqa: E402


@pytest.fixture(scope="session")
def b0_oracle_sd():
    """State dict (torch tensors) of a random B0 oracle at 64×64, shared by the converter tests."""
    pytest.importorskip("torch")
    pytest.importorskip("efficientnet_pytorch")
    return oracle("b0", (64, 64)).state_dict()


@pytest.fixture(scope="session")
def b0_cfg():
    return jparking_config("b0", (64, 64))
