"""Autoregressive trajectory-token decoder and its greedy and beam decoding loops (docs/design.md §4.6–4.8).

Axis legend: B batch, T tokens, S memory tokens, E width (`tf_de_dim`), V vocabulary,
T_max = the positional-embedding length (seq_len − 1 = 62 for the defaults).

Token embedding (V × E) + learned positional embedding (1, T_max, E) → dropout → post-norm
transformer decoder (causal self-attention with PAD keys masked, cross-attention to the memory)
→ linear E → V. Memory layout (`memory_layout`, see `memory_from_fused`): "channels" (the
reference: the fused map (B, C, X·Y) gives C memory tokens of X·Y features) or "cells"
(X·Y tokens of C features).

`__call__(tokens, memory, cache=None)` → (logits (B, T, V) float32, cache): with `cache=None`
it is the teacher-forced pass; with a `KVCache` (from `init_cache(batch)`) it appends the T new
tokens at `cache.index`. Pass `memory=None` once the cache holds the memory's keys/values.

`greedy_decode` runs greedy argmax decoding as one `lax.while_loop` that stops when every row
has emitted EOS or `max_tokens` are out; with `use_cache=False` it re-runs the whole padded
sequence at every step, exactly as the reference does, for checks and benchmarks.
`beam_decode` keeps the `beam_width` most probable sequences instead of one (an option of the
closed-loop planner, `eval.beam_width`; the reference decodes greedily).

Parameter names: torch `trajectory_decoder.embedding.weight` ↔ flax
`trajectory_decoder/embedding/embedding`; `pos_embed` (1, 62, E) ↔ `pos_embed`;
`tf_decoder.layers.N...` ↔ `tf_decoder/layers_N/...`; `output.weight` ↔ `output/kernel`
(transposed), `output.bias` ↔ `output/bias`.
"""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
from flax import linen as nn

from jparking.models.transformer import KVCache, TransformerDecoder


def memory_from_fused(fused_bxyc: jax.Array, layout: str) -> jax.Array:
    """(B, X, Y, C) fused map → decoder memory: "channels" (B, C, X·Y), "cells" (B, X·Y, C)."""
    b, x, y, c = fused_bxyc.shape
    cells = fused_bxyc.reshape(b, x * y, c)
    return jnp.swapaxes(cells, 1, 2) if layout == "channels" else cells


class TrajectoryDecoder(nn.Module):
    vocab_size: int
    max_len: int  # T_max: positional embeddings (seq_len - 1)
    memory_len: int  # S
    dim: int
    heads: int
    num_layers: int
    ff: int
    dropout: float
    embed_dropout: float
    pad: int
    dtype: Any = jnp.float32

    def setup(self):
        self.embedding = nn.Embed(self.vocab_size, self.dim, embedding_init=nn.initializers.normal(1.0))
        self.pos_embed = self.param("pos_embed", nn.initializers.normal(0.02), (1, self.max_len, self.dim),
                                    jnp.float32)
        self.embed_drop = nn.Dropout(self.embed_dropout)
        self.tf_decoder = TransformerDecoder(self.num_layers, self.dim, self.heads, self.ff, self.dropout,
                                             self.dtype)
        self.output = nn.Dense(self.vocab_size, dtype=self.dtype)

    def init_cache(self, batch: int) -> KVCache:
        """An empty cache for `batch` rows (needs no parameters)."""
        return KVCache.zeros(self.num_layers, batch, self.max_len, self.memory_len, self.heads,
                             self.dim // self.heads, self.dtype)

    def __call__(self, tokens_bt: jax.Array, memory_bse: jax.Array | None, cache: KVCache | None = None,
                 train: bool = False) -> tuple[jax.Array, KVCache | None]:
        t = tokens_bt.shape[1]
        x = self.embedding(tokens_bt).astype(self.dtype)
        not_pad = tokens_bt != self.pad
        if cache is None:
            pos = self.pos_embed[:, :t]
            causal = jnp.tril(jnp.ones((t, t), bool))
            mask = causal[None] & not_pad[:, None, :]
        else:
            pos = jax.lax.dynamic_slice_in_dim(self.pos_embed, cache.index, t, axis=1)
            key_valid = jax.lax.dynamic_update_slice_in_dim(cache.key_valid, not_pad, cache.index, axis=1)
            q_pos = cache.index + jnp.arange(t)
            k_pos = jnp.arange(self.max_len)
            mask = (k_pos[None, None, :] <= q_pos[None, :, None]) & key_valid[:, None, :]
            cache = cache.replace(key_valid=key_valid)
        x = self.embed_drop(x + pos.astype(self.dtype), deterministic=not train)
        if memory_bse is not None:
            memory_bse = memory_bse.astype(self.dtype)
        y, cache = self.tf_decoder(x, memory_bse, mask, train, cache)
        return self.output(y).astype(jnp.float32), cache


@flax.struct.dataclass
class DecodeResult:
    tokens: jax.Array  # (B, max_tokens) int32 greedy tokens after BOS; PAD after EOS
    logits: jax.Array | None  # (B, max_tokens, V) float32: logits that produced each token (0 after `steps`)
    steps: jax.Array  # () int32: decoding steps run


def greedy_decode(decoder: TrajectoryDecoder, params, memory_bse: jax.Array, *, bos: int, eos: int,
                  max_tokens: int, use_cache: bool = True, return_logits: bool = True) -> DecodeResult:
    """Greedy decoding from [BOS] in one `lax.while_loop`; stops when every row has emitted EOS
    or `max_tokens` tokens are out. Rows that have ended emit PAD. Jit-able.
    `return_logits=False` leaves `logits` None (saves a (B, max_tokens, V) buffer per step)."""
    b = memory_bse.shape[0]
    pad, v = decoder.pad, decoder.vocab_size
    variables = {"params": params}
    tokens0 = jnp.full((b, max_tokens), pad, jnp.int32)
    logits0 = jnp.zeros((b, max_tokens if return_logits else 0, v), jnp.float32)
    done0 = jnp.zeros((b,), bool)

    def emit(step, last_bv, tokens, logits, done):
        tok = jnp.where(done, pad, jnp.argmax(last_bv, axis=-1).astype(jnp.int32))
        tokens = jax.lax.dynamic_update_slice_in_dim(tokens, tok[:, None], step, axis=1)
        if return_logits:
            logits = jax.lax.dynamic_update_slice_in_dim(logits, last_bv[:, None], step, axis=1)
        return tok, tokens, logits, done | (tok == eos)

    def cond(state):
        return (state[0] < max_tokens) & ~jnp.all(state[-1])

    if use_cache:
        first, cache = decoder.apply(variables, jnp.full((b, 1), bos, jnp.int32), memory_bse,
                                     decoder.init_cache(b))

        def body(state):
            step, cache, last, tokens, logits, done = state
            tok, tokens, logits, done = emit(step, last, tokens, logits, done)
            nxt, cache = decoder.apply(variables, tok[:, None], None, cache)
            return step + 1, cache, nxt[:, 0], tokens, logits, done

        state = (jnp.zeros((), jnp.int32), cache, first[:, 0], tokens0, logits0, done0)
        step, _, _, tokens, logits, _ = jax.lax.while_loop(cond, body, state)
    else:
        if max_tokens + 1 > decoder.max_len:
            raise ValueError(f"max_tokens {max_tokens} + BOS exceeds the decoder length {decoder.max_len}")
        seq0 = jnp.full((b, decoder.max_len), pad, jnp.int32).at[:, 0].set(bos)

        def body(state):
            step, seq, tokens, logits, done = state
            all_logits, _ = decoder.apply(variables, seq, memory_bse)
            last = jax.lax.dynamic_index_in_dim(all_logits, step, axis=1, keepdims=False)
            tok, tokens, logits, done = emit(step, last, tokens, logits, done)
            seq = jax.lax.dynamic_update_slice_in_dim(seq, tok[:, None], step + 1, axis=1)
            return step + 1, seq, tokens, logits, done

        state = (jnp.zeros((), jnp.int32), seq0, tokens0, logits0, done0)
        step, _, tokens, logits, _ = jax.lax.while_loop(cond, body, state)
    return DecodeResult(tokens, logits if return_logits else None, step)


def beam_decode(decoder: TrajectoryDecoder, params, memory_bse: jax.Array, *, bos: int, eos: int,
                max_tokens: int, beam_width: int, length_alpha: float = 1.0) -> DecodeResult:
    """Beam search from [BOS] with the KV cache, in one `lax.while_loop`: each row keeps the
    `beam_width` token sequences of highest summed log-probability; a sequence that has emitted
    EOS continues with PAD at no cost. At the end (every beam ended, or `max_tokens` out) each
    row returns the sequence of highest score / length^`length_alpha` (length: tokens up to and
    including EOS), so that a plan is not preferred for ending early. `beam_width` 1 is greedy
    decoding. Jit-able; `logits` is None."""
    b, k = memory_bse.shape[0], int(beam_width)
    if k < 1:
        raise ValueError(f"beam_width = {beam_width}: expected at least 1")
    pad, v = decoder.pad, decoder.vocab_size
    variables = {"params": params}
    rows = b * k
    memory = jnp.repeat(memory_bse, k, axis=0)  # row r = (batch r // k, beam r % k)
    first, cache = decoder.apply(variables, jnp.full((rows, 1), bos, jnp.int32), memory, decoder.init_cache(rows))
    # only beam 0 is live at the start, so the first step draws its k best tokens from one beam
    score0 = jnp.broadcast_to(jnp.where(jnp.arange(k) == 0, 0.0, -jnp.inf), (b, k))
    ended = jnp.where(jnp.arange(v) == pad, 0.0, -jnp.inf)  # an ended beam only pads
    state0 = (jnp.zeros((), jnp.int32), cache, first[:, 0], jnp.full((b, k, max_tokens), pad, jnp.int32),
              score0.astype(jnp.float32), jnp.zeros((b, k), bool), jnp.zeros((b, k), jnp.int32))

    def cond(state):
        return (state[0] < max_tokens) & ~jnp.all(state[5])

    def body(state):
        step, cache, last, tokens, score, done, length = state
        logp = jax.nn.log_softmax(last.reshape(b, k, v), axis=-1)
        logp = jnp.where(done[..., None], ended, logp)
        best, flat = jax.lax.top_k((score[..., None] + logp).reshape(b, k * v), k)
        parent, tok = flat // v, (flat % v).astype(jnp.int32)
        pick = lambda a: jnp.take_along_axis(a, parent.reshape((b, k) + (1,) * (a.ndim - 2)), axis=1)
        tokens = jax.lax.dynamic_update_slice_in_dim(pick(tokens), tok[..., None], step, axis=2)
        was_done = pick(done)
        length = pick(length) + (~was_done).astype(jnp.int32)
        done = was_done | (tok == eos)
        src = (jnp.arange(b)[:, None] * k + parent).reshape(rows)
        # the beams of a row share its memory, so only the self-attention state follows the parents
        cache = cache.replace(self_k=tuple(a[src] for a in cache.self_k), self_v=tuple(a[src] for a in cache.self_v),
                              key_valid=cache.key_valid[src])
        nxt, cache = decoder.apply(variables, tok.reshape(rows, 1), None, cache)
        return step + 1, cache, nxt[:, 0], tokens, best, done, length

    step, _, _, tokens, score, _, length = jax.lax.while_loop(cond, body, state0)
    ranked = score / jnp.maximum(length, 1).astype(jnp.float32) ** length_alpha
    chosen = jnp.argmax(ranked, axis=1)
    return DecodeResult(jnp.take_along_axis(tokens, chosen[:, None, None], axis=1)[:, 0], None, step)
