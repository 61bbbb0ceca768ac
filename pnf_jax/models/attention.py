"""Pre-layer-norm transformer layers shared by the encoder and the decoder.

Shapes: B examples, Q queries, K keys, D model width, H heads.
Key masks are [B, K] bool (True = a real token). Masked keys get a large finite negative
logit, so a query whose keys are all padding attends uniformly (never NaN); callers zero the
padded inputs first, so even then the result does not depend on padded values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

_MASKED_LOGIT = -1e9


def _fmix32(x: jax.Array) -> jax.Array:
  """The murmur3 finaliser: a cheap bijective mixer of uint32 words."""
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x85EBCA6B)
  x = x ^ (x >> 13)
  x = x * jnp.uint32(0xC2B2AE35)
  return x ^ (x >> 16)


def hash_keep_mask(key: jax.Array, shape: tuple[int, ...], rate: float) -> jax.Array:
  """Bernoulli(1 - rate) mask from a counter-based hash of the element index and one key.

  jax.random.bernoulli runs threefry per element; on the attention probabilities of the
  encoder's cross-attention (4 x 192 x 12,213 per example) that costs more than the matrix
  products on CPU. Here one 32-bit seed is drawn from `key` and each element's bits are
  fmix32(fmix32(index) ^ seed): a fused integer loop, statistically fine for dropout (keep rate
  and correlations are checked in tests/models/test_attention.py).
  """
  seed = jax.random.bits(key, (), jnp.uint32)
  index = jnp.zeros(shape, jnp.uint32)
  stride = 1
  for axis in reversed(range(len(shape))):
    index = index + jax.lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride)
    stride = (stride * shape[axis]) % (1 << 32)
  bits = _fmix32(_fmix32(index) ^ seed)
  return bits >= jnp.uint32(min(int(rate * 2.0**32), 2**32 - 1))


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array | None,
                          dropout: nnx.Dropout | None = None,
                          deterministic: bool = True) -> jax.Array:
  """Softmax attention. q [B,Q,H,Dh], k/v [B,K,H,Dh], key_mask [B,K] or None -> [B,Q,H,Dh].

  Written for CPU speed (measured against jax.nn.dot_product_attention's XLA path, which was
  about 2x slower forward and backward on the encoder's 192 x 12,213 cross-attention): keys and
  values are laid out head-major, the mask is an additive [B,K] bias, and the softmax is
  normalised after the value product (so the [B,H,Q,K] probabilities are never divided). The
  softmax runs in float32 whatever the compute dtype. Dropout, when active, drops attention
  probabilities with a hash mask (see `hash_keep_mask`).
  """
  scale = q.shape[-1] ** -0.5
  kh = jnp.swapaxes(k, 1, 2)  # [B,H,K,Dh]
  vh = jnp.swapaxes(v, 1, 2)
  logits = jnp.einsum("bqhd,bhkd->bhqk", q * jnp.asarray(scale, q.dtype), kh,
                      preferred_element_type=jnp.float32)
  if key_mask is not None:
    logits = logits + jnp.where(key_mask, 0.0, _MASKED_LOGIT)[:, None, None, :]
  peak = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
  weights = jnp.exp(logits - peak)
  total = jnp.sum(weights, axis=-1)  # [B,H,Q]
  if dropout is not None and dropout.rate > 0.0 and not deterministic:
    keep = hash_keep_mask(dropout.rngs(), weights.shape, dropout.rate)
    weights = jnp.where(keep, weights * (1.0 / (1.0 - dropout.rate)), 0.0)
  out = jnp.einsum("bhqk,bhkd->bqhd", weights.astype(v.dtype), vh,
                   preferred_element_type=jnp.float32)
  return (out / jnp.swapaxes(total, 1, 2)[..., None]).astype(v.dtype)


class Mlp(nnx.Module):
  """LayerNorm -> Linear -> GELU -> Linear (the residual is added by the caller)."""

  def __init__(self, d_model: int, ffn_dim: int, *, rngs: nnx.Rngs):
    self.norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.fc1 = nnx.Linear(d_model, ffn_dim, rngs=rngs)
    self.fc2 = nnx.Linear(ffn_dim, d_model, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.fc2(jax.nn.gelu(self.fc1(self.norm(x))))


class AttentionLayer(nnx.Module):
  """Pre-LN multi-head attention with residual, then a pre-LN MLP with residual.

  Self-attention when `cross=False` (one fused QKV projection), otherwise cross-attention from
  queries to a separate key/value sequence (fused KV projection of the normalised keys).
  """

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, *, cross: bool, dropout: float,
               attention_dropout: float, rngs: nnx.Rngs):
    if d_model % num_heads:
      raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
    self.num_heads = num_heads
    self.cross = cross
    self.q_norm = nnx.LayerNorm(d_model, rngs=rngs)
    if cross:
      self.kv_norm = nnx.LayerNorm(d_model, rngs=rngs)
      self.q_proj = nnx.Linear(d_model, d_model, rngs=rngs)
      self.kv_proj = nnx.Linear(d_model, 2 * d_model, rngs=rngs)
    else:
      self.qkv_proj = nnx.Linear(d_model, 3 * d_model, rngs=rngs)
    self.out_proj = nnx.Linear(d_model, d_model, rngs=rngs)
    self.mlp = Mlp(d_model, ffn_dim, rngs=rngs)
    self.attention_dropout = nnx.Dropout(attention_dropout, rngs=rngs)
    self.dropout = nnx.Dropout(dropout, rngs=rngs)

  def _heads(self, x: jax.Array) -> jax.Array:
    return x.reshape(*x.shape[:-1], self.num_heads, x.shape[-1] // self.num_heads)

  def __call__(self, x: jax.Array, context: jax.Array | None = None,
               context_mask: jax.Array | None = None, *, deterministic: bool) -> jax.Array:
    """x [B,Q,D]; context [B,K,D] and context_mask [B,K] for cross-attention -> [B,Q,D]."""
    h = self.q_norm(x)
    if self.cross:
      q = self.q_proj(h)
      k, v = jnp.split(self.kv_proj(self.kv_norm(context)), 2, axis=-1)
      mask = context_mask
    else:
      q, k, v = jnp.split(self.qkv_proj(h), 3, axis=-1)
      mask = None
    o = dot_product_attention(self._heads(q), self._heads(k), self._heads(v), mask,
                              self.attention_dropout, deterministic)
    x = x + self.dropout(self.out_proj(o.reshape(x.shape[:-1] + (-1,))),
                         deterministic=deterministic)
    return x + self.dropout(self.mlp(x), deterministic=deterministic)


def layer_call(deterministic: bool, remat: bool):
  """Returns call(layer, x, context, mask), rematerialised in the backward pass when `remat`."""

  def call(layer, x, context, mask):
    return layer(x, context, mask, deterministic=deterministic)

  return nnx.remat(call) if remat else call
