"""Beam search over the trajectory tokens: exhaustive search by teacher forcing, greedy at one beam,
and the planner with beams on the tiny network."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jparking.models import greedy_decode, make_plan_fn
from jparking.models.parking_model import decoder_fields, dummy_batch
from jparking.models.trajectory_decoder import TrajectoryDecoder, beam_decode

# a decoder over 6 tokens: 0-2 plain, 3 EOS, 4 BOS, 5 PAD; at most 3 tokens per sequence
V, EOS, BOS, PAD, T = 6, 3, 4, 5, 3


@pytest.fixture(scope="module")
def small():
    """A one-layer decoder with random weights whose best sequences greedy decoding misses in
    every row (key 8; checked below), and whose best by mean log-probability differs from the
    best by sum in some rows."""
    dec = TrajectoryDecoder(vocab_size=V, max_len=8, memory_len=4, dim=16, heads=2, num_layers=1, ff=32,
                            dropout=0.0, embed_dropout=0.0, pad=PAD)
    memory = jnp.asarray(np.random.default_rng(0).normal(size=(4, 4, 16)), jnp.float32)
    params = dec.init(jax.random.key(8), jnp.full((4, 1), BOS, jnp.int32), memory)["params"]
    return dec, params, memory


def _every_sequence():
    """Every token sequence the decoder can end with in T steps: up to and including the first EOS."""
    for n in range(1, T + 1):
        for seq in itertools.product(range(V), repeat=n):
            if EOS not in seq[:-1] and (seq[-1] == EOS or n == T):
                yield seq


def _best_by_teacher_forcing(dec, params, memory, alpha):
    """For each memory row: the sequence of highest sum(log p) / length^alpha, every sequence
    scored by a teacher-forced pass (no cache, no search)."""
    seqs = list(_every_sequence())
    inp = np.full((len(seqs), T), PAD, np.int32)
    inp[:, 0] = BOS
    for i, seq in enumerate(seqs):
        inp[i, 1:len(seq)] = seq[:-1]
    best = []
    for row in range(memory.shape[0]):
        mem = jnp.broadcast_to(memory[row], (len(seqs), *memory.shape[1:]))
        logp = np.asarray(jax.nn.log_softmax(dec.apply({"params": params}, jnp.asarray(inp), mem)[0], axis=-1))
        scored = [(sum(float(logp[i, t, tok]) for t, tok in enumerate(seq)) / len(seq) ** alpha, seq)
                  for i, seq in enumerate(seqs)]
        best.append(max(scored))
    return best


def _rows(tokens):
    return [tuple(int(t) for t in row) for row in np.asarray(tokens)]


def test_a_beam_as_wide_as_every_sequence_finds_the_best_one(small):
    dec, params, memory = small
    search = lambda k, alpha: _rows(beam_decode(dec, params, memory, bos=BOS, eos=EOS, max_tokens=T,
                                                beam_width=k, length_alpha=alpha).tokens)
    best = {alpha: [seq + (PAD,) * (T - len(seq)) for _, seq in _best_by_teacher_forcing(dec, params, memory, alpha)]
            for alpha in (0.0, 1.0)}
    assert search(V ** T, 0.0) == best[0.0]
    assert search(V ** T, 1.0) == best[1.0]
    # the check can tell: greedy decoding misses the best sequences, and the length matters
    assert search(1, 0.0) != best[0.0] and best[0.0] != best[1.0]


def test_one_beam_is_greedy_decoding(tiny_cfg, tiny_vars):
    dec = TrajectoryDecoder(**decoder_fields(tiny_cfg))
    d = tiny_cfg.data
    memory = jnp.asarray(np.random.default_rng(1).normal(size=(3, dec.memory_len, dec.dim)), jnp.float32)
    params = dec.init(jax.random.key(0), jnp.full((3, 4), d.bos, jnp.int32), memory)["params"]
    greedy = greedy_decode({"params": {"trajectory_decoder": params}}, tiny_cfg, memory)
    beam = jax.jit(lambda p, m: beam_decode(dec, p, m, bos=d.bos, eos=d.eos, max_tokens=d.item_number * d.num_points,
                                            beam_width=1))(params, memory)
    assert int(greedy.steps) > 1
    np.testing.assert_array_equal(np.asarray(beam.tokens), np.asarray(greedy.tokens))


def test_the_planner_with_beams_plans_the_beam_search_tokens(tiny_cfg, tiny_vars):
    """make_plan_fn(beam_width=4) plans the tokens `beam_decode` finds on the network's memory; one
    beam plans what the greedy planner plans."""
    from jparking.models import ParkingModel
    from jparking.models.parking_model import beam_decode as model_beam_decode
    from jparking.models.trajectory_decoder import memory_from_fused

    b = dummy_batch(tiny_cfg, 2)
    images = jnp.asarray(np.random.default_rng(2).normal(size=b["images"].shape), jnp.float32)
    args = (tiny_vars, images, b["intrinsics"], b["extrinsics"], b["target"])
    greedy = make_plan_fn(tiny_cfg)(*args)
    one = make_plan_fn(tiny_cfg, beam_width=1)(*args)
    beam = make_plan_fn(tiny_cfg, beam_width=4, beam_length_alpha=0.5)(*args)
    np.testing.assert_array_equal(np.asarray(one.tokens), np.asarray(greedy.tokens))
    fused = ParkingModel(tiny_cfg).apply(tiny_vars, *args[1:], method=ParkingModel.encode)
    memory = memory_from_fused(fused, tiny_cfg.model.memory_layout)
    want = jax.jit(lambda v, m: model_beam_decode(v, tiny_cfg, m, 4, 0.5))(tiny_vars, memory)
    np.testing.assert_array_equal(np.asarray(beam.tokens), np.asarray(want.tokens))
    assert beam.points.shape == greedy.points.shape and bool(jnp.all(jnp.isfinite(beam.points)))
