"""Post-norm transformer decoder with PyTorch `nn.TransformerDecoderLayer` semantics.

Axis legend: B batch, T target (query) tokens, S memory tokens / cached keys, H heads, K head dim,
E model width, F feed-forward width, L layers.

Layer (norm_first=False, batch_first, ReLU):
    x = norm1(x + drop(self_attn(x, x, x, mask)))
    x = norm2(x + drop(cross_attn(x, memory, memory)))
    x = norm3(x + drop(linear2(drop(relu(linear1(x))))))
Attention scales by 1/√K and drops attention weights with the layer's dropout; softmax and
LayerNorm (eps 1e-5) run in float32. There is no final norm.

KV cache (`KVCache`): an explicit pytree holding, per layer, the self-attention keys/values of
all positions written so far (fixed capacity T_max) and the cross-attention keys/values of the
memory (projected once), plus which cached keys are valid (written and not PAD) and the write
index. Keys are stored (B, H, K, S) and values (B, H, S, K), the layouts the two attention
matmuls read directly: with keys (B, S, H, K), XLA on CPU re-laid-out every cached key of every
layer at every decoding step (a third of the decode time at batch 1).
`TransformerDecoder.__call__(x, memory, ..., cache)` returns (y, new cache); pass `memory=None`
with a cache whose cross keys are already filled.

Parameter names (for a converter): torch `layers.N.self_attn.in_proj_weight` (3E, E) packs
q, k, v in that order: split it in three and transpose each into flax
`layers_N/self_attn/{q_proj,k_proj,v_proj}/kernel` (E, E) (biases likewise);
`out_proj.weight` → `out_proj/kernel` (transposed); `multihead_attn` is the cross-attention;
`linear1`, `linear2` (transposed kernels), `norm1..3` (`weight` → `scale`) keep their names.
"""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
from flax import linen as nn

# PyTorch initialises the packed in-projection with xavier_uniform.
attn_init = nn.initializers.xavier_uniform()
_NEG = jnp.finfo(jnp.float32).min


@flax.struct.dataclass
class KVCache:
    """Decoder state for incremental decoding: one array per layer (tuples of length L), so a
    step updates each layer's keys in place instead of restacking them."""

    self_k: tuple[jax.Array, ...]  # L × (B, H, K, T_max)
    self_v: tuple[jax.Array, ...]  # L × (B, H, T_max, K)
    cross_k: tuple[jax.Array, ...]  # L × (B, H, K, S)
    cross_v: tuple[jax.Array, ...]  # L × (B, H, S, K)
    key_valid: jax.Array  # (B, T_max) bool: position written and its token is not PAD
    index: jax.Array  # () int32: positions written so far

    @classmethod
    def zeros(cls, layers: int, batch: int, capacity: int, memory_len: int, heads: int, head_dim: int,
              dtype: Any = jnp.float32) -> "KVCache":
        k = lambda n: tuple(jnp.zeros((batch, heads, head_dim, n), dtype) for _ in range(layers))
        v = lambda n: tuple(jnp.zeros((batch, heads, n, head_dim), dtype) for _ in range(layers))
        return cls(k(capacity), v(capacity), k(memory_len), v(memory_len),
                   jnp.zeros((batch, capacity), bool), jnp.zeros((), jnp.int32))


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate q/k/v projections (a packed torch in_proj splits into them)."""

    dim: int
    heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    def setup(self):
        dense = lambda name: nn.Dense(self.dim, dtype=self.dtype, kernel_init=attn_init,
                                      bias_init=nn.initializers.zeros, name=name)
        self.q_proj, self.k_proj, self.v_proj = dense("q_proj"), dense("k_proj"), dense("v_proj")
        self.out_proj = nn.Dense(self.dim, dtype=self.dtype, name="out_proj")
        self.attn_drop = nn.Dropout(self.dropout)

    def _split(self, x: jax.Array) -> jax.Array:
        return x.reshape(x.shape[:-1] + (self.heads, self.dim // self.heads))

    def project_kv(self, kv_bse: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Keys (B, H, K, S) and values (B, H, S, K) of a key/value sequence."""
        k = self._split(self.k_proj(kv_bse)).transpose(0, 2, 3, 1)
        return k, self._split(self.v_proj(kv_bse)).transpose(0, 2, 1, 3)

    def attend(self, q_bte: jax.Array, k_bhks: jax.Array, v_bhsk: jax.Array, mask_bqs: jax.Array | None,
               train: bool) -> jax.Array:
        """Attention of queries (B, T, E) over keys (B, H, K, S) and values (B, H, S, K);
        mask (B, T, S) True = attend."""
        q = self._split(self.q_proj(q_bte))
        scale = (self.dim // self.heads) ** -0.5
        logits = jnp.einsum("bthk,bhks->bhts", q, k_bhks.astype(q.dtype),
                            preferred_element_type=jnp.float32) * scale
        if mask_bqs is not None:
            logits = jnp.where(mask_bqs[:, None], logits, _NEG)
        probs = jax.nn.softmax(logits, axis=-1)
        probs = self.attn_drop(probs, deterministic=not train)
        out = jnp.einsum("bhts,bhsk->bthk", probs.astype(self.dtype), v_bhsk.astype(self.dtype))
        return self.out_proj(out.reshape(out.shape[:2] + (self.dim,)))

    def __call__(self, q_bte, kv_bse, mask_bqs=None, train: bool = False):
        k, v = self.project_kv(kv_bse)
        return self.attend(q_bte, k, v, mask_bqs, train)


class DecoderLayer(nn.Module):
    """One post-norm decoder layer (torch `nn.TransformerDecoderLayer`, ReLU, batch_first)."""

    dim: int
    heads: int
    ff: int
    dropout: float
    dtype: Any = jnp.float32

    def setup(self):
        dt = self.dtype
        self.self_attn = MultiHeadAttention(self.dim, self.heads, self.dropout, dt)
        self.multihead_attn = MultiHeadAttention(self.dim, self.heads, self.dropout, dt)
        self.linear1 = nn.Dense(self.ff, dtype=dt)
        self.linear2 = nn.Dense(self.dim, dtype=dt)
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(epsilon=1e-5, dtype=jnp.float32) for _ in range(3))
        self.drop = nn.Dropout(self.dropout)

    def __call__(self, x, memory, self_mask, train: bool, cache: dict | None = None):
        """x (B, T, E); memory (B, S, E) or None when `cache` holds cross keys; self_mask
        (B, T, T) or, with a cache, (B, T, T_max). Returns (x, layer cache or None)."""
        det = not train
        if cache is None:
            sk, sv = self.self_attn.project_kv(x)
            ck, cv = self.multihead_attn.project_kv(memory)
            new_cache = None
        else:
            k_new, v_new = self.self_attn.project_kv(x)
            idx = cache["index"]
            sk = jax.lax.dynamic_update_slice_in_dim(cache["self_k"], k_new.astype(cache["self_k"].dtype), idx, 3)
            sv = jax.lax.dynamic_update_slice_in_dim(cache["self_v"], v_new.astype(cache["self_v"].dtype), idx, 2)
            if memory is None:
                ck, cv = cache["cross_k"], cache["cross_v"]
            else:
                ck, cv = self.multihead_attn.project_kv(memory)
                ck, cv = ck.astype(cache["cross_k"].dtype), cv.astype(cache["cross_v"].dtype)
            new_cache = {"self_k": sk, "self_v": sv, "cross_k": ck, "cross_v": cv}
        h = self.self_attn.attend(x, sk, sv, self_mask, train)
        x = self.norm1(x + self.drop(h, deterministic=det)).astype(self.dtype)
        h = self.multihead_attn.attend(x, ck, cv, None, train)
        x = self.norm2(x + self.drop(h, deterministic=det)).astype(self.dtype)
        h = self.linear2(self.drop(nn.relu(self.linear1(x)), deterministic=det))
        x = self.norm3(x + self.drop(h, deterministic=det)).astype(self.dtype)
        return x, new_cache


class TransformerDecoder(nn.Module):
    """A stack of `DecoderLayer`s named `layers_0..L-1` (torch `layers.N`), no final norm."""

    num_layers: int
    dim: int
    heads: int
    ff: int
    dropout: float
    dtype: Any = jnp.float32

    def setup(self):
        # a list attribute named `layers` gives the submodules the names layers_0, layers_1, ...
        self.layers = [DecoderLayer(self.dim, self.heads, self.ff, self.dropout, self.dtype)
                       for _ in range(self.num_layers)]

    def init_cache(self, batch: int, capacity: int, memory_len: int) -> KVCache:
        return KVCache.zeros(self.num_layers, batch, capacity, memory_len, self.heads, self.dim // self.heads,
                             self.dtype)

    def __call__(self, x_bte, memory_bse, self_mask=None, train: bool = False, cache: KVCache | None = None):
        """Returns (y (B, T, E), cache advanced by T or None). `cache.key_valid` must already
        include the new positions (the caller knows which tokens are PAD)."""
        if cache is None:
            for layer in self.layers:
                x_bte, _ = layer(x_bte, memory_bse, self_mask, train)
            return x_bte, None
        new = {"self_k": [], "self_v": [], "cross_k": [], "cross_v": []}
        for i, layer in enumerate(self.layers):
            lc = {"self_k": cache.self_k[i], "self_v": cache.self_v[i], "cross_k": cache.cross_k[i],
                  "cross_v": cache.cross_v[i], "index": cache.index}
            x_bte, lc = layer(x_bte, memory_bse, self_mask, train, lc)
            for k in new:
                new[k].append(lc[k])
        return x_bte, cache.replace(index=cache.index + x_bte.shape[1], **{k: tuple(v) for k, v in new.items()})
