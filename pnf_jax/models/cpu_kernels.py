"""XLA:CPU kernels: the model's dense layers, attention, dropout masks and SELU written for
the speed of XLA's CPU backend, each equal in value and gradient to the standard op it stands
for (tests/models/test_cpu_kernels.py).

`model.cpu_kernels` switches them ("auto": on with the CPU backend, where CPU training runs,
and off on GPU and TPU, where the standard ops are the fast ones; "on"; "off"). The model's
modules take the resolved bool and ask this module for their parts (`linear`, `selu`,
`keep_mask`); attention layers call `dot_product_attention` and `normalized_projection` here
when it is on. Parameters are the same either way, so a checkpoint serves both.

Why each kernel (bench/train_step.py measures them, `--cpu_kernels`):
- `Dense`: nnx.Linear with the kernel's gradient as one [C, rows] x [rows, N] product of the
  flattened arrays. Differentiated as written, XLA:CPU copies the cotangent into a transposed
  layout and runs that product outside its fast dot path.
- `dot_product_attention`: an additive [B,K] mask bias, and the softmax normalised after the
  value product (the probabilities are never divided); long key sequences attended one head
  at a time, in query chunks with a matching backward (`_chunked_head`), so that no [B,Q,K]
  array streams through memory several times and K and V are never transposed head-major.
- `normalized_projection`: the LayerNorm's affine folded into the projection that follows it,
  so the long input is standardised once and never scaled and shifted elementwise.
- `hash_keep_mask`: dropout masks from a counter-based hash (jax.random.bernoulli runs
  threefry per element, more than the products cost on CPU).
- `selu`: through exp, not expm1 (XLA:CPU's expm1 is the slower one).
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

SETTINGS = ("auto", "on", "off")


def enabled(setting: str) -> bool:
  """Resolves `model.cpu_kernels`: "auto" is on exactly when JAX computes on the CPU."""
  if setting not in SETTINGS:
    raise ValueError(f"model.cpu_kernels={setting!r}; expected one of {SETTINGS}")
  return setting == "on" or (setting == "auto" and jax.default_backend() == "cpu")


# -- the parts a module asks for ----------------------------------------------------------------

def linear(in_features: int, out_features: int, *, cpu_kernels: bool, rngs: nnx.Rngs,
           **kwargs) -> nnx.Linear:
  """nnx.Linear, or `Dense` (the same parameters and function) with the CPU kernels."""
  cls = Dense if cpu_kernels else nnx.Linear
  return cls(in_features, out_features, rngs=rngs, **kwargs)


_SELU_ALPHA = 1.6732632423543772848170429916717
_SELU_SCALE = 1.0507009873554804934193349852946


def selu(x: jax.Array, cpu_kernels: bool) -> jax.Array:
  """jax.nn.selu; with the CPU kernels through exp, not expm1 (within 3e-7 of it in float32)."""
  if not cpu_kernels:
    return jax.nn.selu(x)
  negative = _SELU_ALPHA * (jnp.exp(jnp.where(x > 0, 0.0, x)) - 1.0)
  return _SELU_SCALE * jnp.where(x > 0, x, negative.astype(x.dtype))


def keep_mask(key: jax.Array, shape: tuple[int, ...], rate: float,
              cpu_kernels: bool) -> jax.Array:
  """A Bernoulli(1 - rate) keep mask: jax.random.bernoulli, or the hash mask on CPU."""
  if cpu_kernels:
    return hash_keep_mask(key, shape, rate)
  return jax.random.bernoulli(key, 1.0 - rate, shape)


# -- dense layers --------------------------------------------------------------------------------

def kernel_gradient(x: jax.Array, g: jax.Array) -> jax.Array:
  """The kernel's gradient of x @ kernel: x [..., C], cotangent g [..., N] -> [C, N]."""
  return x.reshape(-1, x.shape[-1]).T @ g.reshape(-1, g.shape[-1])


def dense_vjp(x: jax.Array, kernel: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The cotangents (dx, dkernel) of x @ kernel for the output cotangent g [..., N]."""
  return (g @ kernel.T).astype(x.dtype), kernel_gradient(x, g).astype(kernel.dtype)


@jax.custom_vjp
def dense(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """x [..., C] @ kernel [C, N] -> [..., N], with the backward pass above."""
  return x @ kernel


def _dense_fwd(x, kernel):
  return x @ kernel, (x, kernel)


def _dense_bwd(residuals, g):
  return dense_vjp(*residuals, g)


dense.defvjp(_dense_fwd, _dense_bwd)


class Dense(nnx.Linear):
  """nnx.Linear (same parameters, initialisers and dtype promotion) computed with `dense`."""

  def __call__(self, inputs: jax.Array) -> jax.Array:  # pylint: disable=arguments-differ
    """inputs [..., in_features] -> [..., out_features]."""
    kernel = self.kernel[...]
    bias = self.bias[...] if self.bias is not None else None
    inputs, kernel, bias = self.promote_dtype((inputs, kernel, bias), dtype=self.dtype)
    y = dense(inputs, kernel)
    if bias is not None:
      y = y + jnp.reshape(bias, (1,) * (y.ndim - 1) + (-1,))
    return y


# -- attention -----------------------------------------------------------------------------------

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
  and correlations are checked in tests/models/test_cpu_kernels.py).
  """
  index = jnp.zeros(shape, jnp.uint32)
  stride = 1
  for axis in reversed(range(len(shape))):
    index = index + jax.lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride)
    stride = (stride * shape[axis]) % (1 << 32)
  return _keep(jax.random.bits(key, (), jnp.uint32), index, rate)


def _keep(seed: jax.Array, index: jax.Array, rate: float) -> jax.Array:
  return _fmix32(_fmix32(index) ^ seed) >= jnp.uint32(min(int(rate * 2.0**32), 2**32 - 1))


def _rows_keep_mask(seed: jax.Array, first: jax.Array, shape: tuple[int, int],
                    rate: float) -> jax.Array:
  """Rows of `hash_keep_mask`: the [R, K] block whose first element has flat index `first`."""
  rows = jax.lax.broadcasted_iota(jnp.uint32, shape, 0)
  cols = jax.lax.broadcasted_iota(jnp.uint32, shape, 1)
  return _keep(seed, first + rows * jnp.uint32(shape[1]) + cols, rate)


# Key sequences at least this long are attended one head at a time (see dot_product_attention).
PER_HEAD_MIN_KEYS = 1024


def _dropped(weights: jax.Array, key: jax.Array, rate: float) -> jax.Array:
  keep = hash_keep_mask(key, weights.shape, rate)
  return jnp.where(keep, weights * (1.0 / (1.0 - rate)), 0.0)


def _unnormalised_softmax(logits: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(exp(logits - max), their sum over the last axis): the softmax before its division."""
  peak = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
  weights = jnp.exp(logits - peak)
  return weights, jnp.sum(weights, axis=-1)


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array | None,
                          dropout: nnx.Dropout | None = None, deterministic: bool = True, *,
                          per_head: bool | None = None) -> jax.Array:
  """Softmax attention. q [B,Q,H,Dh], k/v [B,K,H,Dh], key_mask [B,K] or None -> [B,Q,H,Dh].

  Written for XLA:CPU (`jax.nn.dot_product_attention` is the same function, slower there): the
  mask is an additive [B,K] bias and the softmax is normalised after the value product (so the
  probabilities are never divided). The softmax runs in float32 whatever the compute dtype.
  Dropout, when active, drops attention probabilities with a hash mask (see `hash_keep_mask`).

  Two layouts, one result. Short key sequences (latents, decoder queries) use one head-major
  product for all heads: few, large ops, and their transposes are small. `per_head` (default:
  K >= PER_HEAD_MIN_KEYS) runs `per_head_attention` on each head's [B,K,Dh] slice instead: on
  long key sequences this avoids transposing K and V to head-major (a copy as large as the
  projection; on the 12,213 encoder tokens it cost more than a matrix product).
  """
  if per_head is None:
    per_head = k.shape[1] >= PER_HEAD_MIN_KEYS
  if per_head:
    heads = range(q.shape[2])
    return jnp.stack(per_head_attention([q[:, :, h] for h in heads], [k[:, :, h] for h in heads],
                                        [v[:, :, h] for h in heads], key_mask, dropout,
                                        deterministic), axis=2)
  scale = jnp.asarray(q.shape[-1] ** -0.5, q.dtype)
  logits = jnp.einsum("bqhd,bhkd->bhqk", q * scale, jnp.swapaxes(k, 1, 2),
                      preferred_element_type=jnp.float32)
  if key_mask is not None:
    logits = logits + jnp.where(key_mask, 0.0, _MASKED_LOGIT)[:, None, None, :]
  weights, total = _unnormalised_softmax(logits)  # total [B,H,Q]
  if dropout is not None and dropout.rate > 0.0 and not deterministic:
    weights = _dropped(weights, dropout.rngs(), dropout.rate)
  out = jnp.einsum("bhqk,bhkd->bqhd", weights.astype(v.dtype), jnp.swapaxes(v, 1, 2),
                   preferred_element_type=jnp.float32)
  return (out / jnp.swapaxes(total, 1, 2)[..., None]).astype(v.dtype)


def per_head_attention(qs: Sequence[jax.Array], ks: Sequence[jax.Array], vs: Sequence[jax.Array],
                       key_mask: jax.Array | None, dropout: nnx.Dropout | None = None,
                       deterministic: bool = True) -> list[jax.Array]:
  """The same attention given per head: qs[h] [B,Q,Dh], ks[h]/vs[h] [B,K,Dh] -> [B,Q,Dh] each.

  Each head is its own computation, which XLA can run concurrently; its dropout mask is drawn
  from its own fold of one key. When Q is a multiple of QUERY_CHUNK (the encoder's 192
  latents) a head runs in query chunks with a matching backward (`_chunked_head`), else in one
  pass (`_head`); both give the same values, masks and gradients.
  """
  scale = jnp.asarray(qs[0].shape[-1] ** -0.5, qs[0].dtype)
  bias = None if key_mask is None else jnp.where(key_mask, 0.0, _MASKED_LOGIT)[:, None, :]
  rate = 0.0
  drop_key = None
  if dropout is not None and dropout.rate > 0.0 and not deterministic:
    rate, drop_key = float(dropout.rate), dropout.rngs()
  heads = []
  for h, (q, k, v) in enumerate(zip(qs, ks, vs)):
    key = None if drop_key is None else jax.random.fold_in(drop_key, h)
    if q.shape[1] % QUERY_CHUNK == 0 and q.shape[1] > QUERY_CHUNK:
      seed = jnp.zeros((), jnp.uint32) if key is None else jax.random.bits(key, (), jnp.uint32)
      bias_rows = jnp.zeros((q.shape[0], 1, k.shape[1]), jnp.float32) if bias is None else bias
      heads.append(_chunked_head(q * scale, k, v, bias_rows, seed, rate))
    else:
      heads.append(_head(q * scale, k, v, bias, key, rate))
  return heads


# Queries per chunk of `_chunked_head`: a chunk's logits over a long key sequence stay in cache.
QUERY_CHUNK = 64


def _head(q: jax.Array, k: jax.Array, v: jax.Array, bias: jax.Array | None,
          drop_key: jax.Array | None, rate: float) -> jax.Array:
  """One head, q [B,Q,Dh] (pre-scaled), k/v [B,K,Dh], bias [B,1,K] or None -> [B,Q,Dh]."""
  logits = jnp.einsum("bqd,bkd->bqk", q, k, preferred_element_type=jnp.float32)
  if bias is not None:
    logits = logits + bias
  weights, total = _unnormalised_softmax(logits)  # total [B,Q]
  if drop_key is not None:
    weights = _dropped(weights, drop_key, rate)
  out = jnp.einsum("bqk,bkd->bqd", weights.astype(v.dtype), v, preferred_element_type=jnp.float32)
  return (out / total[..., None]).astype(v.dtype)


def _chunk_weights(q, k, bias, seed, first, rate):
  """One chunk's softmax numerators: (w [C,K] float32, dropped-and-rescaled w, keep mask)."""
  logits = jnp.dot(q, k.T, preferred_element_type=jnp.float32) + bias
  w = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
  if rate == 0.0:
    return w, w, None
  keep = _rows_keep_mask(seed, first, w.shape, rate)
  return w, jnp.where(keep, w * (1.0 / (1.0 - rate)), 0.0), keep


def _chunk_starts(b: int, nq: int, nk: int):
  """Flat index (into a [B,Q,K] mask) of each (example, chunk)'s first element: [B, Q/C]."""
  rows = (jnp.arange(b, dtype=jnp.uint32)[:, None] * jnp.uint32(nq)
          + jnp.arange(nq // QUERY_CHUNK, dtype=jnp.uint32) * jnp.uint32(QUERY_CHUNK))
  return rows * jnp.uint32(nk)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _chunked_head(q: jax.Array, k: jax.Array, v: jax.Array, bias: jax.Array, seed: jax.Array,
                  rate: float) -> jax.Array:
  """`_head` evaluated QUERY_CHUNK queries of one example at a time, with its own backward.

  Each query's softmax row is complete within its chunk, so this is the same arithmetic in
  another loop order: a [chunk, K] block of logits is exponentiated, summed, masked and
  multiplied by V (and, backward, recomputed and differentiated) while still in cache, instead
  of streaming [B,Q,K] arrays through memory several times; no [B,Q,K] array is kept for the
  backward either. Dropout uses the same hash mask as `_head` (flat [B,Q,K] element indices).
  bias is [B,1,K]; seed is the head's uint32 mask seed.
  """
  return _chunked_head_fwd(q, k, v, bias, seed, rate)[0]


def _chunked_head_fwd(q, k, v, bias, seed, rate):
  b, nq, dh = q.shape
  n = nq // QUERY_CHUNK

  def example(args):
    qe, ke, ve, be, starts = args

    def chunk(args):
      qc, first = args
      w, dropped, _ = _chunk_weights(qc, ke, be, seed, first, rate)
      total = jnp.sum(w, axis=-1)
      out = jnp.dot(dropped.astype(ve.dtype), ve, preferred_element_type=jnp.float32)
      return out / total[:, None], total

    return jax.lax.map(chunk, (qe.reshape(n, QUERY_CHUNK, dh), starts))

  out, total = jax.lax.map(example, (q, k, v, bias, _chunk_starts(b, nq, k.shape[1])))
  out = out.reshape(b, nq, v.shape[-1])
  return out.astype(v.dtype), (q, k, v, bias, seed, out, total.reshape(b, nq))


def _chunked_head_bwd(rate, residuals, g):
  q, k, v, bias, seed, out, total = residuals
  b, nq, dh = q.shape
  n = nq // QUERY_CHUNK
  chunked = lambda x: x.reshape(n, QUERY_CHUNK, *x.shape[1:])  # noqa: E731

  def example(args):
    qe, ke, ve, be, ge, oe, te, starts = args

    def chunk(carry, args):
      dk, dv = carry
      qc, gc, oc, tc, first = args
      w, dropped, keep = _chunk_weights(qc, ke, be, seed, first, rate)
      inv = 1.0 / tc
      # out = dropped @ v / total, total = sum(w): through both to the logits (w = exp(.)).
      d_dropped = jnp.dot(gc, ve.T, preferred_element_type=jnp.float32) * inv[:, None]
      d_total = -jnp.sum(gc * oc, axis=-1) * inv
      dw = d_dropped if keep is None else jnp.where(keep, d_dropped * (1.0 / (1.0 - rate)), 0.0)
      d_logits = (dw + d_total[:, None]) * w
      dq = jnp.dot(d_logits, ke.astype(jnp.float32))
      dk = dk + jnp.dot(d_logits.T, qc.astype(jnp.float32))
      dv = dv + jnp.dot((dropped * inv[:, None]).T, gc)
      return (dk, dv), dq

    zeros = jnp.zeros(ke.shape, jnp.float32)
    (dk, dv), dq = jax.lax.scan(chunk, (zeros, zeros),
                                (chunked(qe), chunked(ge), chunked(oe), chunked(te), starts))
    return dq.reshape(nq, dh), dk, dv

  dq, dk, dv = jax.lax.map(example, (q, k, v, bias, g.astype(jnp.float32), out, total,
                                     _chunk_starts(b, nq, k.shape[1])))
  return dq.astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype), None, None


_chunked_head.defvjp(_chunked_head_fwd, _chunked_head_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _column_blocks(x: jax.Array, kernel: jax.Array, bias: jax.Array | None,
                   num_blocks: int) -> tuple[jax.Array, ...]:
  """x @ kernel + bias split into num_blocks column blocks, each its own product.

  Separate products write each block contiguously, so per-head keys and values need no slice
  copies of a fused [.., 2D] output; the backward concatenates the cotangents once and runs the
  two fused products (dx, dkernel), not one per block.
  """
  width = kernel.shape[1] // num_blocks
  blocks = []
  for i in range(num_blocks):
    cols = slice(i * width, (i + 1) * width)
    y = x @ kernel[:, cols]
    blocks.append(y if bias is None else y + bias[cols])
  return tuple(blocks)


def _column_blocks_fwd(x, kernel, bias, num_blocks):
  return _column_blocks(x, kernel, bias, num_blocks), (x, kernel, bias is None)


def _column_blocks_bwd(num_blocks, residuals, cotangents):
  del num_blocks
  x, kernel, no_bias = residuals
  g = jnp.concatenate(cotangents, axis=-1)
  dx, dkernel = dense_vjp(x, kernel, g)
  dbias = None if no_bias else jnp.sum(g.reshape(-1, g.shape[-1]), axis=0)
  return dx, dkernel, dbias


_column_blocks.defvjp(_column_blocks_fwd, _column_blocks_bwd)


def normalized_projection(norm: nnx.LayerNorm, proj: nnx.Linear, x: jax.Array, *,
                          num_blocks: int = 1) -> jax.Array | tuple[jax.Array, ...]:
  """proj(norm(x)) with the norm's scale and bias folded into the projection: [.., D] -> [.., N].

  LN(x) W + c = z (diag(g) W) + (b W + c) with z the standardised x, so the large input (the
  12,213 encoder tokens) is standardised once and never scaled and shifted elementwise; only the
  small [D, N] kernel is. Same parameters and the same function as calling the two modules.
  With num_blocks > 1 the result is returned as that many column blocks (see `_column_blocks`).
  """
  dtype = x.dtype
  x32 = x.astype(jnp.float32)  # statistics in float32, as nnx.LayerNorm computes them
  mean = jnp.mean(x32, axis=-1, keepdims=True)
  var = jnp.maximum(jnp.mean(x32 * x32, axis=-1, keepdims=True) - mean * mean, 0.0)
  z = ((x32 - mean) * jax.lax.rsqrt(var + norm.epsilon)).astype(dtype)
  kernel = proj.kernel[...]
  if norm.scale is not None:
    kernel = norm.scale[...].astype(kernel.dtype)[:, None] * kernel
  shift = None
  if norm.bias is not None:
    shift = norm.bias[...].astype(kernel.dtype) @ proj.kernel[...]
  if proj.bias is not None:
    shift = proj.bias[...] if shift is None else shift + proj.bias[...]
  shift = None if shift is None else shift.astype(dtype)
  if num_blocks == 1:
    out = dense(z, kernel.astype(dtype))
    return out if shift is None else out + shift
  return _column_blocks(z, kernel.astype(dtype), shift, num_blocks)
