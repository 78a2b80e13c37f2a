"""The train state: what it holds, how a run creates it, and how it maps to a checkpoint.

A checkpoint step (train/checkpoint.py, `RunCheckpoints`) holds two trees: `variables`
({"params", "batch_stats"}: all inference needs) and `train` ({"opt_state", "step", "rng"}),
beside JSON metadata. `TrainState.variables` / `.train_part()` are those trees and
`TrainState.from_parts` puts them back together; `initial_state` is the state every run starts
from (its seed's initialisation, or given variables, with a fresh optimiser): the trainer, the
checkpoint converter and the benchmarks all build it here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jparking.config import Config


@struct.dataclass
class TrainState:
    step: jax.Array
    params: dict
    batch_stats: dict
    opt_state: optax.OptState
    rng: jax.Array  # base key; step k uses fold_in(rng, k)

    @property
    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}

    def train_part(self) -> dict:
        return {"opt_state": self.opt_state, "step": self.step, "rng": self.rng}

    @classmethod
    def from_parts(cls, variables: dict, train_part: dict) -> "TrainState":
        return cls(step=train_part["step"], params=variables["params"], batch_stats=variables["batch_stats"],
                   opt_state=train_part["opt_state"], rng=train_part["rng"])


def seed_keys(cfg: Config) -> tuple[jax.Array, jax.Array]:
    """(initialisation key, loop key) of `train.seed`."""
    return tuple(jax.random.split(jax.random.PRNGKey(cfg.train.seed)))


def initial_state(cfg: Config, tx: optax.GradientTransformation, variables: dict | None = None) -> TrainState:
    """Step 0 of a run: `variables` (default: the network initialised from `train.seed`) with
    Adam's moments at zero and the seed's loop key."""
    from jparking.models import init_variables

    init_rng, loop_rng = seed_keys(cfg)
    if variables is None:
        variables = init_variables(cfg, init_rng, batch_size=1)
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=variables.get("batch_stats", {}),
                      opt_state=tx.init(params), rng=loop_rng)
