"""KV-cached greedy decoding against teacher forcing and against the reference's re-run decode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jparking.models import greedy_decode
from jparking.models.parking_model import decoder_fields
from jparking.models.trajectory_decoder import TrajectoryDecoder


@pytest.fixture(scope="module")
def setup(tiny_cfg):
    """The tiny config's decoder alone, with random memory (B=3)."""
    dec = TrajectoryDecoder(**decoder_fields(tiny_cfg))
    rng = np.random.default_rng(0)
    memory = jnp.asarray(rng.normal(size=(3, dec.memory_len, dec.dim)), jnp.float32)
    tokens = jnp.full((3, 4), tiny_cfg.data.bos, jnp.int32)
    params = jax.jit(dec.init)(jax.random.key(0), tokens, memory)["params"]
    return dec, params, memory


@pytest.fixture(scope="module")
def tiny_vars(setup):
    """greedy_decode reads the decoder's parameters out of the whole model's variables."""
    return {"params": {"trajectory_decoder": setup[1]}}


def test_cached_decode_matches_teacher_forcing_and_full_rerun(tiny_cfg, tiny_vars, setup):
    dec, params, memory = setup
    d = tiny_cfg.data
    decode = jax.jit(lambda v, m, c: greedy_decode(v, tiny_cfg, m, use_cache=c), static_argnums=2)
    cached = decode(tiny_vars, memory, True)
    uncached = decode(tiny_vars, memory, False)
    steps = int(cached.steps)
    assert steps == int(uncached.steps) > 1
    np.testing.assert_array_equal(np.asarray(cached.tokens), np.asarray(uncached.tokens))
    # teacher forcing on [BOS, generated tokens]: logits at position t produced token t
    seq = jnp.concatenate([jnp.full((3, 1), d.bos, jnp.int32), cached.tokens[:, :steps - 1]], axis=1)
    logits, _ = jax.jit(dec.apply)({"params": params}, seq, memory)
    np.testing.assert_allclose(np.asarray(cached.logits[:, :steps]), np.asarray(logits), atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(uncached.logits[:, :steps]), np.asarray(logits), atol=1e-5, rtol=0)


def test_cache_step_by_step_equals_one_prefill(setup):
    dec, params, memory = setup
    rng = np.random.default_rng(1)
    toks = jnp.asarray(rng.integers(0, dec.vocab_size, size=(3, 7)), jnp.int32)
    apply = jax.jit(dec.apply)
    full, _ = apply({"params": params}, toks, memory)
    cache = dec.init_cache(3)
    out, cache = apply({"params": params}, toks[:, :3], memory, cache)  # prefill 3, then 1 by 1
    outs = [out]
    for t in range(3, 7):
        out, cache = apply({"params": params}, toks[:, t:t + 1], None, cache)
        outs.append(out)
    assert int(cache.index) == 7
    np.testing.assert_allclose(np.concatenate(outs, axis=1), full, atol=1e-5, rtol=0)


def test_decoding_stops_when_every_row_emitted_eos(tiny_cfg, tiny_vars, setup):
    _, _, memory = setup
    d = tiny_cfg.data
    params = jax.tree.map(lambda x: x, tiny_vars["params"])
    bias = params["trajectory_decoder"]["output"]["bias"]
    params["trajectory_decoder"]["output"]["bias"] = bias.at[d.eos].set(1e4)  # EOS always wins
    res = greedy_decode({"params": params}, tiny_cfg, memory)
    assert int(res.steps) == 1
    assert np.all(np.asarray(res.tokens[:, 0]) == d.eos) and np.all(np.asarray(res.tokens[:, 1:]) == d.pad)
