"""Wayformer scene encoder: per-modality tokens, then latent-query (Perceiver) encoding.

Shapes: E = B*T examples (one per target), A agents, H history steps, P polylines, L points per
polyline, S traffic lights, N = A*H + P*L (+ H*S) input tokens, M latents, D model width.

Fusion (`encoder.fusion`, after the Wayformer paper's ablation):
  early:      every modality's tokens are concatenated and one latent encoder reads them all.
  late:       each modality has its own latent encoder (the latents split evenly between them);
              the decoder reads the concatenated latents.
  factorized: early fusion, but the agent tokens first pass one temporal self-attention layer
              (each agent over its H steps) then one spatial one (the A agents at each step);
              the roadgraph has no time axis and enters unchanged.
`pnf_jax.models.wayformer.Wayformer` wires them: LatentEncoder (early, factorized, with
FactorizedAgentAttention before it) or LateFusionEncoder.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from pnf_jax.data import womd_spec
from pnf_jax.data.batch import AgentHistory, BatchLayout, Roadgraph, TrafficLights
from pnf_jax.models import cpu_kernels as cpu
from pnf_jax.models.attention import AttentionLayer, layer_call

FUSIONS = ("early", "late", "factorized")
# One token per roadgraph point (Wayformer, UniTraj) or per polyline (its points' projections
# max-pooled, then projected again: VectorNet's and MTR's PointNet polyline encoder), which
# cuts the encoder's input tokens by points_per_polyline.
ROADGRAPH_TOKENS = ("points", "polylines")
# One token per agent and history step (Wayformer) or per agent (its steps pooled likewise: MTR's
# agent encoder), num_history times fewer agent tokens.
AGENT_TOKENS = ("steps", "agents")
# One token per traffic-light slot and history step (Wayformer) or per slot (its steps pooled).
# WOMD has 16 slots; most are empty in most scenes, so per-step tokens are mostly padding.
TRAFFIC_LIGHT_TOKENS = ("steps", "lights")


def _masked(x: jax.Array, valid: jax.Array) -> jax.Array:
  """Zeroes padded rows, so nothing downstream can depend on (or be NaN from) padded values."""
  return jnp.where(valid[..., None], x, 0.0)


def _pooled(tokens: jax.Array, valid: jax.Array, axis: int,
            proj: nnx.Linear) -> tuple[jax.Array, jax.Array]:
  """PointNet-style pooling: tokens [E,U,V,D], valid [E,U,V] -> the max over the valid
  entries along `axis` (1 or 2, kept with size 1), projected again; an empty row is zero."""
  masked = jnp.where(valid[..., None], tokens, jnp.finfo(tokens.dtype).min)
  pooled = jnp.max(masked, axis=axis, keepdims=True)
  pooled_valid = jnp.any(valid, axis=axis, keepdims=True)
  return _masked(proj(_masked(pooled, pooled_valid)), pooled_valid), pooled_valid


def with_one_hot(features: jax.Array, ids: jax.Array, depth: int) -> jax.Array:
  """features [..., F] and category ids [...] (-1: none) -> [..., F + depth], the ids' one-hot
  appended. The batch carries categories (agent and roadgraph types, traffic-light states) as
  one byte each, and their one-hots are made here, on the device."""
  onehot = jax.nn.one_hot(ids, depth, dtype=features.dtype)
  return jnp.concatenate([features, onehot], axis=-1)


def _check_choice(key: str, value: str, choices: tuple[str, ...]) -> None:
  if value not in choices:
    raise ValueError(f"encoder.{key}={value!r}; expected one of {choices}")


class TokenGroup(NamedTuple):
  """One modality's tokens on its own grid: tokens [E,U,V,D], valid [E,U,V].

  agents: U = A agents, V = H steps; roadgraph: U = P polylines, V = L points;
  traffic lights: U = H steps, V = S lights.
  """
  name: str
  tokens: jax.Array
  valid: jax.Array

  def flat(self) -> tuple[jax.Array, jax.Array]:
    """(tokens [E,U*V,D], valid [E,U*V])."""
    e = self.tokens.shape[0]
    return self.tokens.reshape(e, -1, self.tokens.shape[-1]), self.valid.reshape(e, -1)


def concatenated(groups: Sequence[TokenGroup]) -> tuple[jax.Array, jax.Array]:
  """All groups' tokens in one sequence: (tokens [E,N,D], valid [E,N])."""
  flat = [g.flat() for g in groups]
  return (jnp.concatenate([t for t, _ in flat], axis=1),
          jnp.concatenate([v for _, v in flat], axis=1))


class SceneTokenizer(nnx.Module):
  """Projects each modality into D and adds learned (zero-initialised) position embeddings.

  Modalities: the target's own history, the other agents' histories (interactions; a token
  per step or per agent: `AGENT_TOKENS`), the roadgraph (a token per point or per polyline:
  `ROADGRAPH_TOKENS`) and traffic-light states (optional; a token per slot and step or per
  slot: `TRAFFIC_LIGHT_TOKENS`).
  """

  def __init__(self, layout: BatchLayout, d_model: int, *, use_traffic_lights: bool,
               rngs: nnx.Rngs, roadgraph_tokens: str = "points", agent_tokens: str = "steps",
               traffic_light_tokens: str = "steps", cpu_kernels: bool = False):
    _check_choice("roadgraph_tokens", roadgraph_tokens, ROADGRAPH_TOKENS)
    _check_choice("agent_tokens", agent_tokens, AGENT_TOKENS)
    _check_choice("traffic_light_tokens", traffic_light_tokens, TRAFFIC_LIGHT_TOKENS)
    self.use_traffic_lights = use_traffic_lights
    self.roadgraph_tokens = roadgraph_tokens
    self.agent_tokens = agent_tokens
    self.traffic_light_tokens = traffic_light_tokens
    self.cpu_kernels = cpu_kernels
    # The names of the token groups `__call__` returns, in order.
    self.modalities = ("agents", "roadgraph") + (("traffic_lights",) if use_traffic_lights else ())
    lin = lambda n: cpu.linear(n, d_model, cpu_kernels=cpu_kernels, rngs=rngs)  # noqa: E731
    zeros = lambda *s: nnx.Param(jnp.zeros(s, jnp.float32))  # noqa: E731
    agent_dim = layout.agent_feature_dim + womd_spec.NUM_AGENT_TYPES
    self.target_proj = lin(agent_dim)
    self.interaction_proj = lin(agent_dim)
    self.roadgraph_proj = lin(layout.roadgraph_feature_dim + womd_spec.NUM_ROADGRAPH_TYPES)
    self.agent_embedding = zeros(layout.num_agents, d_model)  # which agent slot
    self.time_embedding = zeros(layout.num_history, d_model)  # which history step
    self.point_embedding = zeros(layout.points_per_polyline, d_model)  # index along a polyline
    if roadgraph_tokens == "polylines":
      self.polyline_proj = lin(d_model)
    if agent_tokens == "agents":
      self.agent_pool_proj = lin(d_model)
    if use_traffic_lights:
      self.light_proj = lin(layout.traffic_light_feature_dim + womd_spec.NUM_TRAFFIC_LIGHT_STATES)
      self.light_time_embedding = zeros(layout.num_history, d_model)
      if traffic_light_tokens == "lights":
        self.light_pool_proj = lin(d_model)

  def __call__(self, agents: AgentHistory, roadgraph: Roadgraph, lights: TrafficLights,
               agent_offset: jax.Array | None = None) -> list[TokenGroup]:
    """Returns the token groups: agents, roadgraph (and traffic lights), each on its grid.

    Args:
      agents: AgentHistory of [E,...] arrays (features [E,A,H,Fa], type [E,A], valid [E,A,H]).
      roadgraph: Roadgraph of [E,...] arrays (features [E,P,L,Fr], type and valid [E,P,L]).
      lights: TrafficLights of [E,...] arrays (features [E,H,S,Fl], state and valid [E,H,S]);
        ignored without traffic lights.
      agent_offset: optional [E,A,D] added to every token of each agent (the PnF agent path).
    """
    agent_valid, roadgraph_valid, light_valid = agents.valid, roadgraph.valid, lights.valid
    dt = agents.features.dtype  # the compute dtype is the inputs' (see pnf_jax.train.step)
    # An agent's type holds at each of its history steps.
    agent_type = jnp.broadcast_to(agents.type[..., None], agent_valid.shape)
    agent_inputs = _masked(with_one_hot(agents.features, agent_type, womd_spec.NUM_AGENT_TYPES),
                           agent_valid).astype(dt)
    selu = lambda x: cpu.selu(x, self.cpu_kernels)  # noqa: E731
    agent_tokens = jnp.concatenate([
        selu(self.target_proj(agent_inputs[:, :1])),
        selu(self.interaction_proj(agent_inputs[:, 1:])),
    ], axis=1)
    agent_tokens = (agent_tokens + self.agent_embedding[...].astype(dt)[:, None]
                    + self.time_embedding[...].astype(dt))
    if agent_offset is not None:
      agent_tokens = agent_tokens + agent_offset.astype(dt)[:, :, None, :]
    if self.agent_tokens == "agents":  # [E,A,H,D] -> [E,A,1,D]
      agent_tokens, agent_valid = _pooled(agent_tokens, agent_valid, 2, self.agent_pool_proj)
    roads = _masked(with_one_hot(roadgraph.features, roadgraph.type,
                                 womd_spec.NUM_ROADGRAPH_TYPES), roadgraph_valid).astype(dt)
    road_tokens = selu(self.roadgraph_proj(roads)) + self.point_embedding[...].astype(dt)
    if self.roadgraph_tokens == "polylines":  # [E,P,L,D] -> [E,P,1,D]
      road_tokens, roadgraph_valid = _pooled(road_tokens, roadgraph_valid, 2, self.polyline_proj)
    parts = [(agent_tokens, agent_valid), (road_tokens, roadgraph_valid)]
    if self.use_traffic_lights:
      light_inputs = _masked(with_one_hot(lights.features, lights.state,
                                          womd_spec.NUM_TRAFFIC_LIGHT_STATES),
                             light_valid).astype(dt)
      light_tokens = (selu(self.light_proj(light_inputs))
                      + self.light_time_embedding[...].astype(dt)[:, None])
      if self.traffic_light_tokens == "lights":  # [E,H,S,D] -> [E,1,S,D]
        light_tokens, light_valid = _pooled(light_tokens, light_valid, 1, self.light_pool_proj)
      parts.append((light_tokens, light_valid))
    return [TokenGroup(name, t, v) for name, (t, v) in zip(self.modalities, parts)]


class LatentEncoder(nnx.Module):
  """M learned latents cross-attend to the input tokens, then self-attend.

  Cross-attention layer i runs before self-attention layer i for i < num_cross_attention_layers
  (both counts are read from the config; neither is fixed here).
  """

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, num_latents: int,
               num_cross_attention_layers: int, num_self_attention_layers: int, *,
               dropout: float, attention_dropout: float, remat: bool, rngs: nnx.Rngs,
               cpu_kernels: bool = False):
    if num_cross_attention_layers < 1:
      raise ValueError("the encoder needs at least one cross-attention layer")
    if num_cross_attention_layers > max(num_self_attention_layers, 1):
      raise ValueError("num_cross_attention_layers must not exceed num_self_attention_layers")
    self.remat = remat
    self.latents = nnx.Param(0.02 * jax.random.normal(rngs.params(), (num_latents, d_model)))
    kw = dict(dropout=dropout, attention_dropout=attention_dropout, rngs=rngs,
              cpu_kernels=cpu_kernels)
    self.cross_layers = nnx.List([
        AttentionLayer(d_model, num_heads, ffn_dim, cross=True, **kw)
        for _ in range(num_cross_attention_layers)])
    self.self_layers = nnx.List([
        AttentionLayer(d_model, num_heads, ffn_dim, cross=False, **kw)
        for _ in range(num_self_attention_layers)])

  def __call__(self, tokens: jax.Array, token_valid: jax.Array, *,
               deterministic: bool) -> jax.Array:
    """tokens [E,N,D], token_valid [E,N] -> latents [E,M,D]."""
    call = layer_call(deterministic, self.remat)
    x = jnp.broadcast_to(self.latents[...].astype(tokens.dtype),
                         (tokens.shape[0],) + self.latents.shape)
    for i in range(max(len(self.self_layers), len(self.cross_layers))):
      if i < len(self.cross_layers):
        x = call(self.cross_layers[i], x, tokens, token_valid)
      if i < len(self.self_layers):
        x = call(self.self_layers[i], x, None, None)
    return x


class FactorizedAgentAttention(nnx.Module):
  """Self-attention over time within each agent, then over agents within each step.

  Both layers mask invalid steps as keys, so a valid token never reads a padded one; padded
  tokens themselves carry finite values that the latent encoder's mask then hides.
  """

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, *, dropout: float,
               attention_dropout: float, remat: bool, rngs: nnx.Rngs, cpu_kernels: bool = False):
    kw = dict(cross=False, dropout=dropout, attention_dropout=attention_dropout, rngs=rngs,
              cpu_kernels=cpu_kernels)
    self.remat = remat
    self.time_layer = AttentionLayer(d_model, num_heads, ffn_dim, **kw)
    self.space_layer = AttentionLayer(d_model, num_heads, ffn_dim, **kw)

  def __call__(self, tokens: jax.Array, valid: jax.Array, *, deterministic: bool) -> jax.Array:
    """tokens [E,A,H,D], valid [E,A,H] -> [E,A,H,D]."""
    call = layer_call(deterministic, self.remat)
    e, a, h, d = tokens.shape
    x = call(self.time_layer, tokens.reshape(e * a, h, d), None, valid.reshape(e * a, h))
    x = jnp.swapaxes(x.reshape(e, a, h, d), 1, 2).reshape(e * h, a, d)
    x = call(self.space_layer, x, None, jnp.swapaxes(valid, 1, 2).reshape(e * h, a))
    return jnp.swapaxes(x.reshape(e, h, a, d), 1, 2)


class LateFusionEncoder(nnx.Module):
  """One latent encoder per modality, the latents split evenly; outputs concatenated."""

  def __init__(self, modalities: Sequence[str], d_model: int, num_heads: int, ffn_dim: int,
               num_latents: int, num_cross_attention_layers: int,
               num_self_attention_layers: int, **kw):
    if num_latents % len(modalities):
      raise ValueError(f"late fusion splits encoder.num_latents={num_latents} evenly between "
                       f"{len(modalities)} modalities {tuple(modalities)}")
    self.modalities = tuple(modalities)
    self.encoders = nnx.List([
        LatentEncoder(d_model, num_heads, ffn_dim, num_latents // len(modalities),
                      num_cross_attention_layers, num_self_attention_layers, **kw)
        for _ in modalities])

  def __call__(self, groups: Sequence[TokenGroup], *, deterministic: bool) -> jax.Array:
    """groups in `modalities` order -> latents [E,M,D] (each modality's M/len block in order)."""
    if tuple(g.name for g in groups) != self.modalities:
      raise ValueError(f"token groups {[g.name for g in groups]} != {self.modalities}")
    return jnp.concatenate([encoder(*group.flat(), deterministic=deterministic)
                            for encoder, group in zip(self.encoders, groups)], axis=1)
