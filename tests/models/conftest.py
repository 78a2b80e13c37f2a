from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_cfg():
    from jparking.config import load_config
    return load_config(ROOT / "configs" / "tiny.yaml")


@pytest.fixture(scope="session")
def tiny_vars(tiny_cfg):
    """Tiny model variables, initialised once per session (init compiles slowly on CPU)."""
    import jax
    from jparking.models import init_variables
    return init_variables(tiny_cfg, jax.random.key(0), 2)
