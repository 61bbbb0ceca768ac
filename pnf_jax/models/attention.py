"""Pre-layer-norm transformer layers shared by the encoder and the decoder.

Shapes: B examples, Q queries, K keys, D model width, H heads.
Key masks are [B, K] bool (True = a real token). A query whose keys are all padding gets a
finite result (never NaN); callers zero the padded inputs first, so even then the result does
not depend on padded values. The softmax runs in float32 whatever the compute dtype.

The standard ops (nnx.Linear, jax.nn.dot_product_attention, nnx.Dropout) by default; with
`cpu_kernels` the layer computes the same function through `pnf_jax.models.cpu_kernels`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pnf_jax.models import cpu_kernels as cpu


def attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array | None,
              dropout: nnx.Dropout | None = None, deterministic: bool = True) -> jax.Array:
  """Softmax attention. q [B,Q,H,Dh], k/v [B,K,H,Dh], key_mask [B,K] or None -> [B,Q,H,Dh].

  Dropout, when active, drops attention probabilities (nnx.Dropout, rescaled).
  """
  mask = None if key_mask is None else key_mask[:, None, None, :]
  if dropout is None or dropout.rate == 0.0 or deterministic:
    return jax.nn.dot_product_attention(q, k, v, mask=mask)
  # jax.nn.dot_product_attention has no dropout: the same attention, written out.
  logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
  logits = logits * (q.shape[-1] ** -0.5)
  if mask is not None:
    logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
  weights = dropout(jax.nn.softmax(logits, axis=-1), deterministic=False)
  return jnp.einsum("bhqk,bkhd->bqhd", weights.astype(v.dtype), v)


class Mlp(nnx.Module):
  """LayerNorm -> Linear -> GELU -> Linear (the residual is added by the caller)."""

  def __init__(self, d_model: int, ffn_dim: int, *, cpu_kernels: bool, rngs: nnx.Rngs):
    self.norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.fc1 = cpu.linear(d_model, ffn_dim, cpu_kernels=cpu_kernels, rngs=rngs)
    self.fc2 = cpu.linear(ffn_dim, d_model, cpu_kernels=cpu_kernels, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.fc2(jax.nn.gelu(self.fc1(self.norm(x))))


class AttentionLayer(nnx.Module):
  """Pre-LN multi-head attention with residual, then a pre-LN MLP with residual.

  Self-attention when `cross=False` (one fused QKV projection), otherwise cross-attention from
  queries to a separate key/value sequence (one fused KV projection of the normalised keys).
  With `cpu_kernels` the same function runs through `pnf_jax.models.cpu_kernels` (the KV norm's
  affine folded into the projection, long key sequences attended per head).
  """

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, *, cross: bool, dropout: float,
               attention_dropout: float, rngs: nnx.Rngs, cpu_kernels: bool = False):
    if d_model % num_heads:
      raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
    self.num_heads = num_heads
    self.cross = cross
    self.cpu_kernels = cpu_kernels
    lin = lambda n, m: cpu.linear(n, m, cpu_kernels=cpu_kernels, rngs=rngs)  # noqa: E731
    self.q_norm = nnx.LayerNorm(d_model, rngs=rngs)
    if cross:
      self.kv_norm = nnx.LayerNorm(d_model, rngs=rngs)
      self.q_proj = lin(d_model, d_model)
      self.kv_proj = lin(d_model, 2 * d_model)
    else:
      self.qkv_proj = lin(d_model, 3 * d_model)
    self.out_proj = lin(d_model, d_model)
    self.mlp = Mlp(d_model, ffn_dim, cpu_kernels=cpu_kernels, rngs=rngs)
    self.attention_dropout = nnx.Dropout(attention_dropout, rngs=rngs)
    self.dropout = nnx.Dropout(dropout, rngs=rngs)

  def _heads(self, x: jax.Array) -> jax.Array:
    return x.reshape(*x.shape[:-1], self.num_heads, x.shape[-1] // self.num_heads)

  def __call__(self, x: jax.Array, context: jax.Array | None = None,
               context_mask: jax.Array | None = None, *, deterministic: bool) -> jax.Array:
    """x [B,Q,D]; context [B,K,D] for cross-attention -> [B,Q,D].

    context_mask [B,K] masks the keys: the context's in cross-attention, x's own (then K = Q) in
    self-attention; None attends to every key.
    """
    if self.cpu_kernels:
      o = self._cpu_attention(x, context, context_mask, deterministic)
    else:
      h = self.q_norm(x)
      if self.cross:
        q = self.q_proj(h)
        k, v = jnp.split(self.kv_proj(self.kv_norm(context)), 2, axis=-1)
      else:
        q, k, v = jnp.split(self.qkv_proj(h), 3, axis=-1)
      o = attention(self._heads(q), self._heads(k), self._heads(v), context_mask,
                    self.attention_dropout, deterministic).reshape(x.shape[:-1] + (-1,))
    x = x + self.dropout(self.out_proj(o), deterministic=deterministic)
    return x + self.dropout(self.mlp(x), deterministic=deterministic)

  def _cpu_attention(self, x, context, context_mask, deterministic: bool) -> jax.Array:
    """The attention block through the CPU kernels: [B,Q,D] before the output projection."""
    h = self.q_norm(x)
    if self.cross and context.shape[1] >= cpu.PER_HEAD_MIN_KEYS:
      # Long key sequence: each head's keys and values come out of the projection as their own
      # contiguous block (no slice copies), and are attended per head.
      q = self.q_proj(h)
      blocks = cpu.normalized_projection(self.kv_norm, self.kv_proj, context,
                                         num_blocks=2 * self.num_heads)
      dh = q.shape[-1] // self.num_heads
      qs = [q[..., i * dh:(i + 1) * dh] for i in range(self.num_heads)]
      return jnp.concatenate(cpu.per_head_attention(
          qs, blocks[:self.num_heads], blocks[self.num_heads:], context_mask,
          self.attention_dropout, deterministic), axis=-1)
    if self.cross:
      q = self.q_proj(h)
      k, v = jnp.split(cpu.normalized_projection(self.kv_norm, self.kv_proj, context), 2, axis=-1)
    else:
      q, k, v = jnp.split(self.qkv_proj(h), 3, axis=-1)
    o = cpu.dot_product_attention(self._heads(q), self._heads(k), self._heads(v), context_mask,
                                  self.attention_dropout, deterministic)
    return o.reshape(x.shape[:-1] + (-1,))


def layer_call(deterministic: bool, remat: bool):
  """Returns call(layer, x, context, mask), rematerialised in the backward pass when `remat`."""

  def call(layer, x, context, mask):
    return layer(x, context, mask, deterministic=deterministic)

  return nnx.remat(call) if remat else call
