"""Mixed precision: bfloat16 compute with float32 parameters (traced only, nothing compiled)."""

from pathlib import Path
import jax
import jax.numpy as jnp
from jax.extend import core as jcore

ROOT = Path(__file__).resolve().parents[2]
from jparking.config import load_config
from jparking.models import ParkingModel, init_variables
from jparking.models.parking_model import dummy_batch


def _eqns(jaxpr):
    """Every equation, nested ones (jit, while, ...) included."""
    for e in jaxpr.eqns:
        yield e
        for p in e.params.values():
            if isinstance(p, jcore.ClosedJaxpr):
                yield from _eqns(p.jaxpr)
            elif isinstance(p, jcore.Jaxpr):
                yield from _eqns(p)


def test_bfloat16_compute_keeps_float32_params_and_outputs():
    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["model.dtype=bfloat16"])
    variables = jax.eval_shape(lambda r: init_variables(cfg, r, 2), jax.random.key(0))
    assert {x.dtype for x in jax.tree.leaves(variables)} == {jnp.dtype("float32")}
    batch = dummy_batch(cfg, 2)
    fwd = lambda v, b: ParkingModel(cfg).apply(v, b, train=False)
    out = jax.eval_shape(fwd, variables, batch)
    assert out["logits"].dtype == jnp.float32
    jaxpr = jax.make_jaxpr(fwd)(variables, batch).jaxpr
    heavy = [e for e in _eqns(jaxpr) if e.primitive.name in ("dot_general", "conv_general_dilated")]
    in_bf16 = [e for e in heavy if all(v.aval.dtype == jnp.bfloat16 for v in e.invars)]
    assert len(in_bf16) >= 0.9 * len(heavy), f"{len(in_bf16)} of {len(heavy)} matmuls/convs in bfloat16"
    # softmax in float32: every exp runs in float32
    exps = [e for e in _eqns(jaxpr) if e.primitive.name == "exp"]
    assert exps and all(e.invars[0].aval.dtype == jnp.float32 for e in exps)
