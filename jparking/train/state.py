"""The train state: what it holds, how a run creates it, and how it maps to a checkpoint.

A checkpoint step (train/checkpoint.py, `RunCheckpoints`) holds two trees: `variables`
({"params", "batch_stats"}: all inference needs) and `train` ({"opt_state", "step", "rng"}),
beside JSON metadata. `TrainState.variables` / `.train_part()` are those trees and
`TrainState.from_parts` puts them back together; `initial_state` is the state every run starts
from (its seed's initialisation, or given variables, with a fresh optimiser): the trainer, the
checkpoint converter and the benchmarks all build it here.

With `train.ema_decay` > 0 the state also holds the parameters' moving average (`ema`), and the
average is what `variables` gives, so that everything that reads a checkpoint's variables
(evaluation, export, the next closed-loop round's fine-tuning) reads the average; the raw
parameters the optimiser steps then travel in the train part, as "params".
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
    ema: dict | None = None  # the parameters' moving average (train.ema_decay > 0), else None

    @property
    def variables(self) -> dict:
        """What inference uses: the moving average where there is one, else the parameters."""
        return {"params": self.params if self.ema is None else self.ema, "batch_stats": self.batch_stats}

    def train_part(self) -> dict:
        part = {"opt_state": self.opt_state, "step": self.step, "rng": self.rng}
        if self.ema is not None:
            part["params"] = self.params
        return part

    @classmethod
    def from_parts(cls, variables: dict, train_part: dict) -> "TrainState":
        averaged = "params" in train_part
        return cls(step=train_part["step"], params=train_part["params"] if averaged else variables["params"],
                   batch_stats=variables["batch_stats"], opt_state=train_part["opt_state"], rng=train_part["rng"],
                   ema=variables["params"] if averaged else None)


def update_ema(cfg: Config, state: TrainState, params: dict) -> dict | None:
    """The moving average after the step that made `params` (step `state.step` + 1): the decay
    ramps up as min(ema_decay, (1 + t) / (10 + t)) with t = state.step, so that the first steps'
    parameters, far from the later ones, do not linger in it. None when there is no average."""
    if state.ema is None:
        return None
    t = state.step.astype(jnp.float32)
    d = jnp.minimum(cfg.train.ema_decay, (1.0 + t) / (10.0 + t))
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema, params)


def seed_keys(cfg: Config) -> tuple[jax.Array, jax.Array]:
    """(initialisation key, loop key) of `train.seed`."""
    return tuple(jax.random.split(jax.random.PRNGKey(cfg.train.seed)))


def initial_state(cfg: Config, tx: optax.GradientTransformation, variables: dict | None = None) -> TrainState:
    """Step 0 of a run: `variables` (default: the network initialised from `train.seed`) with
    Adam's moments at zero and the seed's loop key (and, with train.ema_decay, the average
    starting at those parameters)."""
    from jparking.models import init_variables

    init_rng, loop_rng = seed_keys(cfg)
    if variables is None:
        variables = init_variables(cfg, init_rng, batch_size=1)
    params = variables["params"]
    ema = params if cfg.train.ema_decay > 0 else None
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=variables.get("batch_stats", {}),
                      opt_state=tx.init(params), rng=loop_rng, ema=ema)
