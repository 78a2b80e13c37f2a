"""Fixtures of the interop tests."""

import pytest

from tests.interop.interop_common import jparking_config, oracle


@pytest.fixture(scope="session")
def b0_oracle_sd():
    """State dict (torch tensors) of a random B0 oracle at 64×64, shared by the converter tests."""
    pytest.importorskip("torch")
    pytest.importorskip("efficientnet_pytorch")
    return oracle("b0", (64, 64)).state_dict()


@pytest.fixture(scope="session")
def b0_cfg():
    return jparking_config("b0", (64, 64))
