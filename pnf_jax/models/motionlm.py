"""MotionLM: an autoregressive decoder of motion tokens over the shared scene encoder, with PnF.

Flow per target: the scene encoding (`pnf_jax.models.scene_encoder`, PnF's agent offsets
before it and its scene offset on it, as for Wayformer) -> a causal transformer over the
(token step, modelled agent) sequence that cross-attends to the encoding -> next-action logits
on the Verlet grid (`pnf_jax.models.motion_tokens`).

Sequence: position s*N + n holds agent n's input at token step s: the start token at s = 0,
else its action of step s-1 (teacher forcing: the ground truth shifted by one), plus step,
agent and current-state embeddings. A step's prediction reads every modelled agent's earlier
actions (`causal_mask`): agents act simultaneously within a step, as in MotionLM.
N = 1 agent per example for the marginal task (every target is its own example), N = 2 with
`motionlm.joint_pairs` (targets 2p and 2p+1 decoded jointly in 2p's frame: `MotionLM`).

Inference (`forecast`) samples `num_rollouts` rollouts per example in one jitted loop over the
S steps, with a key-value cache (each step runs the N new tokens only) or without (each step
reruns the whole sequence; the same tokens, for the benchmark and the test), then aggregates
them into `aggregation.num_output_modes` scored modes (`aggregation.rollout_modes`) and returns
the same `Prediction` type as Wayformer. Each example's random stream is keyed by its scenario
id and target index, so a forecast does not depend on batch composition or device count.

The decoder's layers take `model.dropout` (residual dropout); `model.attention_dropout` and
`model.remat` apply to the shared encoder only. The ground truth is tokenised from float32
targets whatever the compute dtype (`pnf_jax.train.step` keeps the targets uncast).

Shapes: B scenarios, T targets, E = B*T examples, R rollouts, N modelled agents, S token steps,
V actions, M encoding tokens, D width, H heads.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from ml_collections import config_dict

from pnf_jax.data import frames
from pnf_jax.data.batch import AGENT_FEATURES, Batch, BatchLayout
from pnf_jax.data.batch import columns as batch_columns
from pnf_jax.models import aggregation
from pnf_jax.models import cpu_kernels as cpu
from pnf_jax.models.attention import Mlp
from pnf_jax.models.motion_tokens import MotionTokenizer
from pnf_jax.models.outputs import Prediction, TokenLogits
from pnf_jax.models.scene_encoder import SceneEncoderModel

# The modelled agent's current state fed to every one of its tokens: its AGENT_FEATURES at the
# current step (position, heading, velocity, size) in the example's frame.
_STATE_DIM = 8


def causal_mask(num_steps: int, num_agents: int) -> np.ndarray:
  """[S*N, S*N] bool: query (s, n) may attend to key (s', n') iff s' <= s. Position (s', n')
  holds agent n's action of step s'-1, so each step's prediction reads every modelled agent's
  earlier actions and none of this step's: agents act at once within a step (MotionLM)."""
  step = np.arange(num_steps * num_agents) // num_agents
  return step[None, :] <= step[:, None]


def sampling_logits(logits: jax.Array, temperature: float, top_k: int,
                    top_p: float) -> jax.Array:
  """The logits to sample from [..., V]: divided by the temperature, then -inf outside the
  top_k largest (0: no limit) and outside the nucleus, the fewest most probable actions whose
  probability reaches top_p (1: no limit; the most probable action is always kept). Ties at a
  boundary are kept. Temperature 0 is greedy: the logits unchanged (the caller takes argmax)."""
  _check_settings(temperature, top_k, top_p)
  if temperature == 0:
    return logits
  x = logits / temperature
  if 0 < top_k < x.shape[-1]:
    kth = jax.lax.top_k(x, top_k)[0][..., -1:]
    x = jnp.where(x >= kth, x, -jnp.inf)
  if top_p < 1.0:
    ordered = -jnp.sort(-x, axis=-1)  # descending
    probs = jax.nn.softmax(ordered, axis=-1)
    keep = jnp.cumsum(probs, axis=-1) - probs < top_p  # the mass before it is short of top_p
    last = jnp.sum(keep, axis=-1, keepdims=True) - 1
    threshold = jnp.take_along_axis(ordered, last, axis=-1)
    x = jnp.where(x >= threshold, x, -jnp.inf)
  return x


def _check_settings(temperature: float, top_k: int, top_p: float) -> None:
  if temperature < 0 or top_k < 0 or not 0.0 < top_p <= 1.0:
    raise ValueError(f"sampling: temperature={temperature} (>= 0), top_k={top_k} (>= 0), "
                     f"top_p={top_p} (in (0, 1])")


def draw(logits: jax.Array, gumbel: jax.Array, temperature: float) -> jax.Array:
  """The sampled action [...] of `sampling_logits` output [..., V] (Gumbel-max; argmax when
  the temperature is 0)."""
  if temperature == 0:
    return jnp.argmax(logits, axis=-1).astype(jnp.int32)
  return jnp.argmax(logits + gumbel, axis=-1).astype(jnp.int32)


def example_keys(seed: int, scenario_id: jax.Array, num_targets: int) -> jax.Array:
  """[B*T] PRNG keys, one per example, from the seed, a hash of the scenario id [B,32] uint8
  and the target index."""
  weights = np.array([pow(31, i, 2 ** 32) for i in range(scenario_id.shape[-1])], np.uint32)
  digest = jnp.sum(scenario_id.astype(jnp.uint32) * jnp.asarray(weights), axis=-1,
                   dtype=jnp.uint32)  # wraps mod 2**32
  base = jax.random.key(seed)
  per_scenario = jax.vmap(lambda h: jax.random.fold_in(base, h))(digest)
  keys = jax.vmap(lambda k: jax.vmap(lambda i: jax.random.fold_in(k, i))(
      jnp.arange(num_targets)))(per_scenario)
  return keys.reshape(-1)


class Sampling(NamedTuple):
  """How rollouts draw their actions (`sampling_logits`), and whether through the cache."""
  temperature: float
  top_k: int
  top_p: float
  kv_cache: bool


class _Heads:
  """Splits and merges attention heads."""

  def __init__(self, num_heads: int):
    self.num_heads = num_heads

  def split(self, x: jax.Array) -> jax.Array:
    return x.reshape(*x.shape[:-1], self.num_heads, x.shape[-1] // self.num_heads)

  @staticmethod
  def merge(x: jax.Array) -> jax.Array:
    return x.reshape(*x.shape[:-2], -1)


class CausalSelfAttention(nnx.Module):
  """Pre-LN masked self-attention with residual, over a whole sequence or one step at a time
  through a key-value cache."""

  def __init__(self, d_model: int, num_heads: int, *, dropout: float, rngs: nnx.Rngs,
               cpu_kernels: bool):
    self.heads = nnx.static(_Heads(num_heads))
    self.norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.qkv_proj = cpu.linear(d_model, 3 * d_model, cpu_kernels=cpu_kernels, rngs=rngs)
    self.out_proj = cpu.linear(d_model, d_model, cpu_kernels=cpu_kernels, rngs=rngs)
    self.dropout = nnx.Dropout(dropout, rngs=rngs)

  def _qkv(self, x: jax.Array):
    return [self.heads.split(p) for p in jnp.split(self.qkv_proj(self.norm(x)), 3, axis=-1)]

  def _out(self, x, o, deterministic):
    return x + self.dropout(self.out_proj(self.heads.merge(o)), deterministic=deterministic)

  def __call__(self, x: jax.Array, mask: jax.Array, *, deterministic: bool) -> jax.Array:
    """x [B,L,D], mask [L,L] (True: may attend) -> [B,L,D]."""
    q, k, v = self._qkv(x)
    o = jax.nn.dot_product_attention(q, k, v, mask=mask[None, None])
    return self._out(x, o, deterministic)

  def step(self, x: jax.Array, cache: tuple[jax.Array, jax.Array], offset: jax.Array,
           mask_rows: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """x [B,N,D], the step's tokens at sequence positions offset..offset+N-1; cache (k, v)
    [B,L,H,Dh]; mask_rows [N,L] -> ([B,N,D], the cache with this step's keys written)."""
    q, k, v = self._qkv(x)
    cache_k = jax.lax.dynamic_update_slice_in_dim(cache[0], k.astype(cache[0].dtype), offset, 1)
    cache_v = jax.lax.dynamic_update_slice_in_dim(cache[1], v.astype(cache[1].dtype), offset, 1)
    o = jax.nn.dot_product_attention(q, cache_k, cache_v, mask=mask_rows[None, None])
    return self._out(x, o, True), (cache_k, cache_v)


class ContextAttention(nnx.Module):
  """Pre-LN cross-attention from the tokens to the scene encoding, with residual. The
  encoding's keys and values are projected once (`project`) and shared by all the rollouts of
  an example: its R rollouts' queries attend as one group."""

  def __init__(self, d_model: int, num_heads: int, *, dropout: float, rngs: nnx.Rngs,
               cpu_kernels: bool):
    self.heads = nnx.static(_Heads(num_heads))
    lin = lambda n, m: cpu.linear(n, m, cpu_kernels=cpu_kernels, rngs=rngs)  # noqa: E731
    self.q_norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.kv_norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.q_proj = lin(d_model, d_model)
    self.kv_proj = lin(d_model, 2 * d_model)
    self.out_proj = lin(d_model, d_model)
    self.dropout = nnx.Dropout(dropout, rngs=rngs)

  def project(self, encoding: jax.Array) -> tuple[jax.Array, jax.Array]:
    """encoding [E,M,D] -> keys, values [E,M,H,Dh]."""
    k, v = jnp.split(self.kv_proj(self.kv_norm(encoding)), 2, axis=-1)
    return self.heads.split(k), self.heads.split(v)

  def __call__(self, x: jax.Array, kv, num_rollouts: int, *, deterministic: bool) -> jax.Array:
    """x [E*R,L,D] (an example's R rollouts consecutive) -> [E*R,L,D]."""
    er, length, d = x.shape
    grouped = x.reshape(er // num_rollouts, num_rollouts * length, d)
    q = self.heads.split(self.q_proj(self.q_norm(grouped)))
    o = jax.nn.dot_product_attention(q, kv[0], kv[1])
    out = self.dropout(self.out_proj(self.heads.merge(o)), deterministic=deterministic)
    return x + out.reshape(er, length, d)


class DecoderLayer(nnx.Module):
  """Causal self-attention, cross-attention to the encoding, then an MLP (each pre-LN)."""

  def __init__(self, d_model: int, num_heads: int, ffn_dim: int, *, dropout: float,
               rngs: nnx.Rngs, cpu_kernels: bool):
    kw = dict(dropout=dropout, rngs=rngs, cpu_kernels=cpu_kernels)
    self.self_attention = CausalSelfAttention(d_model, num_heads, **kw)
    self.context_attention = ContextAttention(d_model, num_heads, **kw)
    self.mlp = Mlp(d_model, ffn_dim, cpu_kernels=cpu_kernels, rngs=rngs)
    self.dropout = nnx.Dropout(dropout, rngs=rngs)

  def __call__(self, x, kv, mask, num_rollouts: int, *, deterministic: bool):
    x = self.self_attention(x, mask, deterministic=deterministic)
    x = self.context_attention(x, kv, num_rollouts, deterministic=deterministic)
    return x + self.dropout(self.mlp(x), deterministic=deterministic)

  def step(self, x, kv, cache, offset, mask_rows, num_rollouts: int):
    x, cache = self.self_attention.step(x, cache, offset, mask_rows)
    x = self.context_attention(x, kv, num_rollouts, deterministic=True)
    return x + self.mlp(x), cache


class MotionDecoder(nnx.Module):
  """Next-action logits for N agents over S token steps, reading a scene encoding."""

  def __init__(self, tokenizer: MotionTokenizer, d_model: int, num_heads: int, ffn_dim: int,
               num_layers: int, num_agents: int, *, dropout: float, rngs: nnx.Rngs,
               cpu_kernels: bool = False):
    if num_layers < 1:
      raise ValueError("motionlm.num_layers: the decoder needs at least one layer")
    self.tokenizer = nnx.static(tokenizer)
    self.num_agents = num_agents
    self.num_heads = num_heads
    self.token_embed = nnx.Embed(tokenizer.num_actions + 1, d_model, rngs=rngs)
    self.step_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(),
                                                         (tokenizer.num_steps, d_model)))
    self.agent_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (num_agents, d_model)))
    self.state_proj = cpu.linear(_STATE_DIM, d_model, cpu_kernels=cpu_kernels, rngs=rngs)
    self.layers = nnx.List([DecoderLayer(d_model, num_heads, ffn_dim, dropout=dropout,
                                         rngs=rngs, cpu_kernels=cpu_kernels)
                            for _ in range(num_layers)])
    self.norm = nnx.LayerNorm(d_model, rngs=rngs)
    self.head = cpu.linear(d_model, tokenizer.num_actions, cpu_kernels=cpu_kernels, rngs=rngs)

  def _context(self, encoding: jax.Array):
    return [layer.context_attention.project(encoding) for layer in self.layers]

  def _inputs(self, tokens: jax.Array, steps, state: jax.Array) -> jax.Array:
    """tokens [B',N,L] inputs at token steps `steps` [L]; state [B',N,8] -> [B',N,L,D]."""
    x = self.token_embed(tokens) + self.step_embed[...][steps][None, None]
    x = x + self.agent_embed[...][None, :, None] + self.state_proj(state)[:, :, None]
    return x

  def _logits(self, x: jax.Array) -> jax.Array:
    return self.head(self.norm(x).astype(jnp.float32))

  def teacher_forced(self, encoding: jax.Array, state: jax.Array, tokens: jax.Array, *,
                     deterministic: bool) -> jax.Array:
    """encoding [E,M,D], state [E,N,8], ground-truth tokens [E,N,S] -> logits [E,N,S,V]."""
    kv = self._context(encoding)
    return self._sequence_logits(tokens, state, kv, 1, deterministic)

  def _sequence_logits(self, tokens, state, kv, num_rollouts: int, deterministic: bool):
    """Logits [B',N,S,V] of every step from the actions `tokens` [B',N,S] shifted by one."""
    b, n, s = tokens.shape
    start = jnp.full((b, n, 1), self.tokenizer.start_token, tokens.dtype)
    inputs = jnp.concatenate([start, tokens[..., :-1]], axis=-1)
    x = self._inputs(inputs, np.arange(s), state)  # [B',N,S,D]
    x = jnp.swapaxes(x, 1, 2).reshape(b, s * n, -1)  # position s*N + n
    mask = jnp.asarray(causal_mask(s, n))
    for layer, layer_kv in zip(self.layers, kv):
      x = layer(x, layer_kv, mask, num_rollouts, deterministic=deterministic)
    return jnp.swapaxes(self._logits(x).reshape(b, s, n, -1), 1, 2)

  def sample(self, encoding: jax.Array, state: jax.Array, keys: jax.Array, num_rollouts: int,
             *, temperature: float, top_k: int, top_p: float, kv_cache: bool = True
             ) -> jax.Array:
    """Rollouts [E,R,N,S] of actions: encoding [E,M,D], state [E,N,8], keys [E] (step s of
    example e draws its Gumbel noise from fold_in(keys[e], s), with or without the cache)."""
    e, n = state.shape[:2]
    s, r = self.tokenizer.num_steps, num_rollouts
    kv = self._context(encoding)
    state = jnp.repeat(state, r, axis=0)  # [E*R,N,8]
    num_actions = self.tokenizer.num_actions

    def choose(logits, step):  # logits [E*R,N,V] -> [E*R,N]
      noise = jax.vmap(lambda k: jax.random.gumbel(jax.random.fold_in(k, step),
                                                   (r, n, num_actions)))(keys)
      return draw(sampling_logits(logits, temperature, top_k, top_p),
                  noise.reshape(e * r, n, num_actions), temperature)

    if not kv_cache:
      def rerun(tokens, step):
        logits = self._sequence_logits(tokens, state, kv, r, True)  # [E*R,N,S,V]
        chosen = choose(jax.lax.dynamic_index_in_dim(logits, step, 2, keepdims=False), step)
        return jax.lax.dynamic_update_index_in_dim(tokens, chosen, step, 2), None

      empty = jnp.full((e * r, n, s), self.tokenizer.centre_action, jnp.int32)
      tokens, _ = jax.lax.scan(rerun, empty, jnp.arange(s))
      return tokens.reshape(e, r, n, s)

    mask = jnp.asarray(causal_mask(s, n))
    d = encoding.shape[-1]
    shape = (e * r, s * n, self.num_heads, d // self.num_heads)
    caches = [(jnp.zeros(shape, encoding.dtype), jnp.zeros(shape, encoding.dtype))
              for _ in self.layers]

    def advance(carry, step):
      previous, caches = carry
      x = self._inputs(previous[..., None], step[None], state)[:, :, 0]  # [E*R,N,D]
      rows = jax.lax.dynamic_slice_in_dim(mask, step * n, n, 0)
      new_caches = []
      for layer, layer_kv, cache in zip(self.layers, kv, caches):
        x, cache = layer.step(x, layer_kv, cache, step * n, rows, r)
        new_caches.append(cache)
      chosen = choose(self._logits(x), step)
      return (chosen, new_caches), chosen

    start = jnp.full((e * r, n), self.tokenizer.start_token, jnp.int32)
    _, tokens = jax.lax.scan(advance, (start, caches), jnp.arange(s))  # [S,E*R,N]
    return jnp.moveaxis(tokens, 0, -1).reshape(e, r, n, s)


class MotionLM(SceneEncoderModel):
  """`model(batch, deterministic=...) -> TokenLogits` (teacher forcing, for the loss);
  `forecast(batch) -> Prediction` (rollouts aggregated into scored modes).

  With `motionlm.joint_pairs` the targets 2p and 2p+1 of a scenario are one joint group (WOMD's
  interactive split lists its pair as the two tracks_to_predict): both are decoded in target
  2p's frame from its scene encoding, each reading the other's earlier actions; target 2p+1's
  state and future are moved into that frame for the tokens and its rollouts back into its
  own frame for the output, so the Prediction (per target, the marginal of the joint
  rollouts) and the loss keep their per-target layout."""

  def __init__(self, config: config_dict.ConfigDict, layout: BatchLayout, *, rngs: nnx.Rngs,
               intention_points=None, pnf_column_masks=None):
    """pnf_column_masks: as for Wayformer. intention_points: unused (MotionLM has none)."""
    del intention_points
    common = self._build_encoder(config, layout, rngs)
    m = config.motionlm
    self.joint_pairs = bool(m.joint_pairs)
    if self.joint_pairs and layout.num_targets % 2:
      raise ValueError(f"motionlm.joint_pairs pairs targets 2p and 2p+1: data.num_targets="
                       f"{layout.num_targets} must be even")
    self.motion_tokens = nnx.static(MotionTokenizer.for_layout(
        m.num_bins, m.max_delta_m, m.token_interval_s, layout.timing.step_seconds,
        layout.num_future))
    self.decoder = MotionDecoder(self.motion_tokens, config.d_model, config.num_heads,
                                 config.ffn_dim, m.num_layers, 2 if self.joint_pairs else 1,
                                 dropout=config.dropout, rngs=rngs,
                                 cpu_kernels=common["cpu_kernels"])
    check_sampling(config)
    self.num_rollouts = int(m.num_rollouts)
    self.sampling = nnx.static(Sampling(float(m.temperature), int(m.top_k), float(m.top_p),
                                        bool(m.kv_cache)))
    self.sample_seed = int(m.sample_seed)
    a = config.aggregation
    self.num_modes = int(a.num_output_modes)
    self.nms_threshold = float(a.nms_threshold)
    self.kmeans_iterations = int(a.kmeans_iterations)
    self._build_pnf(config, layout, rngs, pnf_column_masks)

  def _groups(self, batch: Batch) -> "_Groups":
    """The decoded groups: G = B*T single targets, or G = B*T/2 pairs in their first
    target's frame."""
    b, t = batch.targets.valid.shape
    now = batch.agents.features[:, :, 0, -1]  # [B,T,8] each target now, own frame
    targets = batch.targets
    if not self.joint_pairs:
      flat = lambda x: x.reshape((b * t, 1) + x.shape[2:])  # noqa: E731
      return _Groups(batch, flat(now), flat(targets.future_xy), flat(targets.future_valid),
                     None)
    first = lambda x: x[:, 0::2]  # noqa: E731
    second = lambda x: x[:, 1::2]  # noqa: E731
    pair = _PairFrame.of(targets.frame_origin, targets.frame_heading)
    moved = second(now)
    moved = jnp.concatenate([pair.to_first(columns(moved, "x", "y")),
                             pair.rotate(columns(moved, "cos_heading", "sin_heading")),
                             pair.rotate(columns(moved, "velocity_x", "velocity_y")),
                             columns(moved, "length", "width")], axis=-1)
    g = b * (t // 2)
    stack = lambda u, v: jnp.stack([u, v], axis=2).reshape((g, 2) + u.shape[2:])  # noqa: E731
    encoded = dataclasses.replace(
        batch, agents=jax.tree.map(first, batch.agents),
        roadgraph=jax.tree.map(first, batch.roadgraph),
        traffic_lights=jax.tree.map(first, batch.traffic_lights),
        targets=jax.tree.map(first, batch.targets),
        mllm=jax.tree.map(first, batch.mllm))
    return _Groups(encoded, stack(first(now), moved),
                   stack(first(targets.future_xy), pair.to_first(second(targets.future_xy))),
                   stack(first(targets.future_valid), second(targets.future_valid)), pair)

  def __call__(self, batch: Batch, *, deterministic: bool) -> TokenLogits:
    b, t = batch.targets.valid.shape
    groups = self._groups(batch)
    encoding = self.encode(groups.encoded, deterministic=deterministic)
    xy, velocity = columns(groups.now, "x", "y"), columns(groups.now, "velocity_x", "velocity_y")
    tokens, valid = self.motion_tokens.tokenize(groups.future_xy, groups.future_valid, xy,
                                                velocity)  # [G,N,S]
    logits = self.decoder.teacher_forced(encoding, groups.now, tokens,
                                         deterministic=deterministic)
    lead = (b, t, 1, self.motion_tokens.num_steps)  # group-major, agent-minor: target order
    return TokenLogits(logits=logits.reshape(lead + logits.shape[-1:]),
                       tokens=tokens.reshape(lead), valid=valid.reshape(lead))

  def rollouts(self, batch: Batch) -> jax.Array:
    """[E,R,F,2] sampled trajectories of each example's target in its own frame at the
    record's steps."""
    b, t = batch.targets.valid.shape
    groups = self._groups(batch)
    encoding = self.encode(groups.encoded, deterministic=True)
    keys = example_keys(self.sample_seed, batch.scenario_id, t)
    if self.joint_pairs:
      keys = keys.reshape(b, t)[:, 0::2].reshape(-1)
    tokens = self.decoder.sample(encoding, groups.now, keys, self.num_rollouts,
                                 **self.sampling._asdict())  # [G,R,N,S]
    start = columns(groups.now, "x", "y")[:, None]  # [G,1,N,2]
    v0 = columns(groups.now, "velocity_x", "velocity_y")[:, None]
    paths = self.motion_tokens.upsample(self.motion_tokens.detokenize(tokens, start, v0),
                                        start)  # [G,R,N,F,2]
    if groups.pair is not None:  # the second agent back into its own frame
      g, r, n, f, _ = paths.shape
      own = groups.pair.from_first(paths[:, :, 1].reshape(b, t // 2, r, f, 2))
      paths = paths.at[:, :, 1].set(own.reshape(g, r, f, 2))
    return jnp.swapaxes(paths, 1, 2).reshape((b * t,) + paths.shape[1:2] + paths.shape[3:])

  def forecast(self, batch: Batch) -> Prediction:
    b, t = batch.targets.valid.shape
    modes, mass = aggregation.rollout_modes(self.rollouts(batch), self.num_modes,
                                            self.nms_threshold, self.kmeans_iterations)
    # Unit Gaussians around the mode means: the metrics read only means and scores.
    gmm = jnp.concatenate([modes, jnp.zeros(modes.shape[:-1] + (3,), modes.dtype)], axis=-1)
    return Prediction(gmm=gmm.reshape((b, t) + gmm.shape[1:]),
                      mode_logits=jnp.log(jnp.maximum(mass, 1e-9)).reshape(b, t, -1))


class _Groups(NamedTuple):
  """What the decoder reads per group of G: the batch its encoding comes from (one example
  per group), each agent's state now [G,N,8], future [G,N,F,2] and validity [G,N,F] in the
  group's frame, and the pair frames (None for single targets)."""
  encoded: Batch
  now: jax.Array
  future_xy: jax.Array
  future_valid: jax.Array
  pair: "_PairFrame | None"


class _PairFrame(NamedTuple):
  """Target 2p+1's frame seen from target 2p's: relative heading [B,P] and origin [B,P,2]."""
  cos: jax.Array
  sin: jax.Array
  origin: jax.Array

  @classmethod
  def of(cls, frame_origin, frame_heading) -> "_PairFrame":
    h0, h1 = frame_heading[:, 0::2], frame_heading[:, 1::2]
    delta = frame_origin[:, 1::2] - frame_origin[:, 0::2]
    c0, s0 = jnp.cos(h0), jnp.sin(h0)
    origin = jnp.stack(frames.rotate(delta[..., 0], delta[..., 1], c0, -s0), axis=-1)
    return cls(jnp.cos(h1 - h0), jnp.sin(h1 - h0), origin)

  def rotate(self, v: jax.Array) -> jax.Array:
    """Vectors [B,P,...,2] of the second frame in the first's axes."""
    c, s = self._expand(self.cos, v), self._expand(self.sin, v)
    return jnp.stack(frames.rotate(v[..., 0], v[..., 1], c, s), axis=-1)

  def to_first(self, xy: jax.Array) -> jax.Array:
    """Points [B,P,...,2] of the second frame -> the first frame."""
    return self.rotate(xy) + self._expand_point(self.origin, xy)

  def from_first(self, xy: jax.Array) -> jax.Array:
    """Points [B,P,...,2] of the first frame -> the second frame."""
    v = xy - self._expand_point(self.origin, xy)
    c, s = self._expand(self.cos, v), self._expand(self.sin, v)
    return jnp.stack(frames.rotate(v[..., 0], v[..., 1], c, -s), axis=-1)

  @staticmethod
  def _expand(value: jax.Array, like: jax.Array) -> jax.Array:
    """[B,P] -> broadcastable against like[..., 0] ([B,P,...])."""
    return value.reshape(value.shape + (1,) * (like.ndim - 1 - value.ndim))

  @staticmethod
  def _expand_point(point: jax.Array, like: jax.Array) -> jax.Array:
    """[B,P,2] -> broadcastable against like ([B,P,...,2])."""
    return point.reshape(point.shape[:2] + (1,) * (like.ndim - 3) + (2,))


def columns(features: jax.Array, first: str, last: str) -> jax.Array:
  """AGENT_FEATURES columns first..last of [..., 8] features."""
  return batch_columns(features, AGENT_FEATURES, first, last)


def check_sampling(config: config_dict.ConfigDict) -> None:
  """Raises ValueError on sampling or aggregation settings MotionLM cannot use."""
  m = config.motionlm
  _check_settings(float(m.temperature), int(m.top_k), float(m.top_p))
  n = config.aggregation.num_output_modes
  if m.num_rollouts < n:
    raise ValueError(f"motionlm.num_rollouts={m.num_rollouts}: fewer rollouts than the "
                     f"{n} modes to output (aggregation.num_output_modes)")
