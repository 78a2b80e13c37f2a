"""Shared fixtures of the simulator tests: a tiny generated dataset (low resolution, 3 tasks)."""

from __future__ import annotations

import pytest

from jparking.config import SimConfig

# Low resolution keeps the dataset tests fast; the layout is the same at 480×270.
TINY_SIM = SimConfig(render_size=(96, 54))


@pytest.fixture(scope="session")
def tiny_sim() -> SimConfig:
    return TINY_SIM


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from jparking.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("simdata")
    tasks = generate_dataset(out, 2, 1, seed=5, scenes=("B", "C"), workers=1, sim_cfg=TINY_SIM, progress=False)
    return out, tasks
