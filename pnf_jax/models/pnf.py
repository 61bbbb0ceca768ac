"""Plug-and-Forecast fusion: MLLM multi-hots -> embeddings added through a gain.

Agent level (VSA answers x_i, [.., D_a]):  z_i = emb_a(x_i),  alpha_i = g_a(z_i),
  f_i' = f_i + alpha_i * z_i, added to every input token of agent i before the encoder.
Scene level (SC answers x_S, [.., D_s]):   z_S = emb_S(x_S),  alpha_S = g_S(z_S),
  f_S' = f_S + alpha_S * z_S, added to every encoder output token before the decoder.

emb_* are linear maps without bias, so an unanswered agent or scene (all-zero multi-hot)
gives z = 0 and adds exactly nothing: missing annotations degrade to the baseline model.
The gain g is one of (the paper's ablation):
  "learned":  tanh(MLP(z)), a 2-layer MLP to one scalar per agent / scene;
  "constant": tanh(c) with one learned scalar c per path, not conditioned on z;
  "none":     1 (plain addition).
Reasoning groups (type, signal, intention, scene) are switched by masking multi-hot columns:
the caller passes the masks (`pnf_jax.mllm.vocab.column_masks`), so this module knows only
their widths.
Answer dropout (`answer_dropout`, training only): each multi-hot row (an agent's answers in a
target's example, the scene's answers in a target's example) is dropped whole with this
probability, as if that agent or scene had not been annotated, so the model learns to forecast
without them and leans on them less where they mislead.

The module only needs the feature width it adds into, so it plugs into any encoder/decoder
that has per-agent tokens and a scene encoding (the MotionLM model reuses it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pnf_jax.models import cpu_kernels as cpu
from pnf_jax.models import presets

GAINS = presets.PNF_GAINS


class Gain(nnx.Module):
  """Scalar gain in (-1, 1) per embedding row: z [..., D] -> [..., 1]."""

  def __init__(self, kind: str, dim: int, hidden_dim: int, initial_gain: float = 0.0, *,
               rngs: nnx.Rngs, cpu_kernels: bool = False):
    if kind not in GAINS:
      raise ValueError(f"unknown PnF gain {kind!r}; expected one of {GAINS}")
    if not -1.0 < initial_gain < 1.0:
      raise ValueError(f"PnF initial_gain={initial_gain}: must lie in (-1, 1) (a tanh)")
    self.kind = kind
    # By default the gate starts closed (alpha = 0, as Flamingo's tanh gates): a +PnF model
    # starts as its baseline and opens the gate as far as the answers help; the gradient
    # reaching the gate at alpha = 0 is <z, dL/df'>, so it opens from the first step.
    # `initial_gain` starts every row's alpha at that value instead.
    logit = float(np.arctanh(initial_gain))
    if kind == "learned":
      self.fc1 = cpu.linear(dim, hidden_dim, cpu_kernels=cpu_kernels, rngs=rngs)
      self.fc2 = cpu.linear(hidden_dim, 1, kernel_init=nnx.initializers.zeros_init(),
                            bias_init=nnx.initializers.constant(logit), cpu_kernels=cpu_kernels,
                            rngs=rngs)
    elif kind == "constant":
      self.logit = nnx.Param(jnp.full((), logit, jnp.float32))

  def __call__(self, z: jax.Array) -> jax.Array:
    if self.kind == "learned":
      return jnp.tanh(self.fc2(jax.nn.relu(self.fc1(z))))
    if self.kind == "constant":
      return jnp.tanh(self.logit[...]).astype(z.dtype) * jnp.ones(z.shape[:-1] + (1,), z.dtype)
    return jnp.ones(z.shape[:-1] + (1,), z.dtype)


class GatedEmbedding(nnx.Module):
  """x [..., in_dim] -> alpha * emb(mask * x) [..., dim], zero where x is zero."""

  def __init__(self, in_dim: int, dim: int, column_mask: np.ndarray, gain: str,
               gain_hidden_dim: int, initial_gain: float = 0.0, *, rngs: nnx.Rngs,
               cpu_kernels: bool = False, embed_fan_in: int = 0):
    # A multi-hot row activates one column per question of its class, not all in_dim: the
    # init variance 1/fan_in with `embed_fan_in` > 0 is set by the columns a row can
    # activate, so the embedding's scale does not follow the vocabulary's width.
    init = ({"kernel_init": nnx.initializers.normal(stddev=float(embed_fan_in) ** -0.5)}
            if embed_fan_in > 0 else {})  # else nnx.Linear's own: variance 1/in_dim
    self.embed = cpu.linear(in_dim, dim, use_bias=False, cpu_kernels=cpu_kernels, rngs=rngs,
                            **init)
    self.gain = Gain(gain, dim, gain_hidden_dim, initial_gain, rngs=rngs,
                     cpu_kernels=cpu_kernels)
    # Static (hashable) column indices kept by the enabled groups; None keeps every column.
    kept = tuple(int(i) for i in np.flatnonzero(column_mask))
    self.kept_columns = None if len(kept) == in_dim else kept
    self.in_dim = in_dim

  def _masked(self, x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32)
    if self.kept_columns is not None:
      mask = np.zeros(self.in_dim, np.float32)
      mask[list(self.kept_columns)] = 1.0
      x = x * mask
    return x

  def __call__(self, x: jax.Array, dtype=jnp.float32) -> jax.Array:
    z = self.embed(self._masked(x))
    return (self.gain(z) * z).astype(dtype)

  def opening(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """x [..., in_dim] -> (|alpha| [...], ||alpha * z|| [...], answered [...] bool): how far
    the gate is open (its sign the embedding can absorb) and the size of what it adds, per
    row; a row is answered where a kept column is non-zero."""
    x = self._masked(x)
    z = self.embed(x).astype(jnp.float32)
    alpha = jnp.abs(self.gain(z)[..., 0].astype(jnp.float32))
    return alpha, alpha * jnp.linalg.norm(z, axis=-1), jnp.any(x != 0, axis=-1)


class PnfFusion(nnx.Module):
  """The agent-level and scene-level PnF paths for a model of width `dim`.

  agent_column_mask [D_a] / scene_column_mask [D_s]: 1 on the multi-hot columns the enabled
  reasoning groups keep; a path whose mask has no columns is off.
  """

  def __init__(self, dim: int, agent_column_mask: np.ndarray, scene_column_mask: np.ndarray,
               *, gain: str = "learned", gain_hidden_dim: int = 8, initial_gain: float = 0.0,
               use_agent: bool = True, use_scene: bool = True, answer_dropout: float = 0.0,
               embed_fan_in: tuple[int, int] = (0, 0), rngs: nnx.Rngs,
               cpu_kernels: bool = False):
    if not 0.0 <= answer_dropout < 1.0:
      raise ValueError(f"PnF answer_dropout={answer_dropout}: must lie in [0, 1)")
    agent = scene = None
    if use_agent and len(agent_column_mask) > 0:
      agent = GatedEmbedding(len(agent_column_mask), dim, agent_column_mask, gain,
                             gain_hidden_dim, initial_gain, rngs=rngs, cpu_kernels=cpu_kernels,
                             embed_fan_in=int(embed_fan_in[0]))
    if use_scene and len(scene_column_mask) > 0:
      scene = GatedEmbedding(len(scene_column_mask), dim, scene_column_mask, gain,
                             gain_hidden_dim, initial_gain, rngs=rngs, cpu_kernels=cpu_kernels,
                             embed_fan_in=int(embed_fan_in[1]))
    self.agent = nnx.data(agent)
    self.scene = nnx.data(scene)
    # Only its RNG stream is used (rows are dropped whole and not rescaled: a kept row must
    # look exactly as at evaluation). Made only when on, so other streams stay as they were.
    self.answer_drop = nnx.data(nnx.Dropout(answer_dropout, rngs=rngs)
                                if answer_dropout > 0.0 else None)
    self.cpu_kernels = cpu_kernels

  def _dropped(self, multihot: jax.Array, deterministic: bool) -> jax.Array:
    if self.answer_drop is None or deterministic:
      return multihot
    keep = cpu.keep_mask(self.answer_drop.rngs(), multihot.shape[:-1] + (1,),
                         float(self.answer_drop.rate), self.cpu_kernels)
    return jnp.where(keep, multihot, jnp.zeros_like(multihot))

  def opening(self, agent_multihot: jax.Array, scene_multihot: jax.Array
              ) -> dict[str, jax.Array]:
    """How far each path's gate is open: over the answered rows (agents [..., A, D_a], scenes
    [..., D_s]: per target, so a scenario counts once per target), the mean |alpha|
    (`<path>_gate`) and the mean norm of the offset it adds (`<path>_offset`), NaN where no
    row is answered, and how many are (`<path>_answered`).
    Without answer dropout: what evaluation adds."""
    out = {}
    for name, path, x in (("agent", self.agent, agent_multihot),
                          ("scene", self.scene, scene_multihot)):
      if path is None:
        continue
      alpha, size, answered = path.opening(x)
      count = jnp.sum(answered)
      mean = lambda v: jnp.where(count > 0, jnp.sum(jnp.where(answered, v, 0.0)) /
                                 jnp.maximum(count, 1), jnp.nan)
      out[f"{name}_gate"], out[f"{name}_offset"] = mean(alpha), mean(size)
      out[f"{name}_answered"] = count
    return out

  def agent_offset(self, agent_multihot: jax.Array, dtype=jnp.float32, *,
                   deterministic: bool = True) -> jax.Array | None:
    """[..., A, D_a] -> [..., A, dim] to add to agent i's features (None if the path is off)."""
    if self.agent is None:
      return None
    return self.agent(self._dropped(agent_multihot, deterministic), dtype)

  def scene_offset(self, scene_multihot: jax.Array, dtype=jnp.float32, *,
                   deterministic: bool = True) -> jax.Array | None:
    """[..., D_s] -> [..., dim] to add to the scene encoding (None if the path is off)."""
    if self.scene is None:
      return None
    return self.scene(self._dropped(scene_multihot, deterministic), dtype)

