"""GMM decoder: K mode queries attend to the scene encoding and emit per-step Gaussians.

A mode's query is learned; with intention points (`pnf_jax.models.intention_points`) it also
carries an embedding of the point the mode is anchored on for the target's type.

Shapes: E examples, M encoding tokens, K modes, F future steps, D model width, C agent types.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pnf_jax.models import intention_points as points_lib
from pnf_jax.models import cpu_kernels as cpu
from pnf_jax.models.attention import AttentionLayer, layer_call

# Intention points are metres; the embedding reads them in units of this many metres.
_POINT_SCALE_M = 20.0


class GmmDecoder(nnx.Module):
  """Each layer: cross-attention from the queries to the encoding, then self-attention."""

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, num_modes: int, num_layers: int,
               num_future: int, *, dropout: float, attention_dropout: float, remat: bool,
               rngs: nnx.Rngs, intention_points=None, cpu_kernels: bool = False):
    """intention_points: None (learned queries only) or [C,K,2] anchors (their values may be
    placeholders when a checkpoint will be restored over them)."""
    if num_layers < 1:
      raise ValueError("the decoder needs at least one layer")
    self.remat = remat
    self.num_future = num_future
    lin = lambda n, m: cpu.linear(n, m, cpu_kernels=cpu_kernels, rngs=rngs)  # noqa: E731
    self.queries = nnx.Param(0.1 * jax.random.normal(rngs.params(), (num_modes, d_model)))
    points, point_embed = None, None
    if intention_points is not None:
      if tuple(intention_points.shape[1:]) != (num_modes, 2):
        raise ValueError(f"intention points {tuple(intention_points.shape)}: expected "
                         f"[types, {num_modes}, 2] (one point per mode)")
      points = points_lib.IntentionPoints(jnp.asarray(intention_points, jnp.float32))
      point_embed = nnx.Sequential(lin(2, d_model), jax.nn.relu, lin(d_model, d_model))
    self.intention_points = nnx.data(points)
    self.point_embed = nnx.data(point_embed)
    kw = dict(dropout=dropout, attention_dropout=attention_dropout, rngs=rngs,
              cpu_kernels=cpu_kernels)
    self.cross_layers = nnx.List([AttentionLayer(d_model, num_heads, ffn_dim, cross=True, **kw)
                                  for _ in range(num_layers)])
    self.self_layers = nnx.List([AttentionLayer(d_model, num_heads, ffn_dim, cross=False, **kw)
                                 for _ in range(num_layers)])
    self.norm = nnx.LayerNorm(d_model, rngs=rngs)
    # Heads in float32: their outputs are metres and log-scales.
    self.trajectory_head = lin(d_model, num_future * 5)
    self.logit_head = lin(d_model, 1)

  def __call__(self, encoding: jax.Array, target_type: jax.Array, *, deterministic: bool):
    """encoding [E,M,D], target_type [E] (WOMD types; picks the intention points) ->
    (gmm [E,K,F,5], mode_logits [E,K], points [E,K,2] or None); rho squashed into (-1, 1)."""
    call = layer_call(deterministic, self.remat)
    e = encoding.shape[0]
    x = jnp.broadcast_to(self.queries[...].astype(encoding.dtype), (e,) + self.queries.shape)
    points = None
    if self.intention_points is not None:
      points = points_lib.for_targets(self.intention_points[...], target_type)  # [E,K,2]
      x = x + self.point_embed(points / _POINT_SCALE_M).astype(encoding.dtype)
    for cross, self_attention in zip(self.cross_layers, self.self_layers):
      x = call(cross, x, encoding, None)
      x = call(self_attention, x, None, None)
    x = self.norm(x).astype(jnp.float32)
    raw = self.trajectory_head(x).reshape(e, x.shape[1], self.num_future, 5)
    gmm = jnp.concatenate([raw[..., :4], jnp.tanh(raw[..., 4:])], axis=-1)
    return gmm, self.logit_head(x)[..., 0], points
