"""The scene encoder both decoders read: tokens (+ PnF agent offsets) -> latent encoder(s)
(`encoder.fusion`) -> (+ PnF scene offset). Wayformer's GMM decoder and MotionLM's token
decoder subclass it, so PnF attaches to both in the same two places.

Shapes: B scenarios, T targets, E = B*T examples, M encoding tokens, D model width.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import Batch, BatchLayout, flatten_targets
from pnf_jax.models import cpu_kernels as cpu
from pnf_jax.models.encoder import (FUSIONS, FactorizedAgentAttention, LatentEncoder,
                                    LateFusionEncoder, SceneTokenizer, concatenated)
from pnf_jax.models.pnf import PnfFusion


class SceneEncoderModel(nnx.Module):
  """Base of the models: `encode(batch) -> [E, M, D]`; subclasses add a decoder.

  A subclass calls `_build_encoder` then `_build_pnf` (in its own order: parameter draws
  follow construction order) and sets nothing else these names use.
  """

  def _build_encoder(self, config: config_dict.ConfigDict, layout: BatchLayout,
                     rngs: nnx.Rngs) -> dict:
    """The tokenizer, the latent encoder(s) and the factorized layer; returns the layer
    settings (`dropout`, `remat`, `rngs`, `cpu_kernels`, ...) a decoder shares."""
    fusion = config.encoder.fusion
    if fusion not in FUSIONS:
      raise ValueError(f"encoder.fusion={fusion!r}; expected one of {FUSIONS}")
    d = config.d_model
    cpu_kernels = cpu.enabled(config.cpu_kernels)
    common = dict(dropout=config.dropout, attention_dropout=config.attention_dropout,
                  remat=config.remat, rngs=rngs, cpu_kernels=cpu_kernels)
    if fusion == "factorized" and config.encoder.agent_tokens != "steps":
      raise ValueError("encoder.fusion='factorized' attends over each agent's history steps: "
                       f"it needs encoder.agent_tokens='steps', not {config.encoder.agent_tokens!r}")
    self.tokenizer = SceneTokenizer(layout, d, use_traffic_lights=config.encoder.use_traffic_lights,
                                    roadgraph_tokens=config.encoder.roadgraph_tokens,
                                    agent_tokens=config.encoder.agent_tokens,
                                    traffic_light_tokens=config.encoder.traffic_light_tokens,
                                    rngs=rngs, cpu_kernels=cpu_kernels)
    sizes = (d, config.num_heads, config.ffn_dim, config.encoder.num_latents,
             config.encoder.num_cross_attention_layers, config.encoder.num_self_attention_layers)
    self.late_fusion = fusion == "late"
    if self.late_fusion:
      self.encoder = LateFusionEncoder(self.tokenizer.modalities, *sizes, **common)
    else:
      self.encoder = LatentEncoder(*sizes, **common)
    factorized = None
    if fusion == "factorized":
      factorized = FactorizedAgentAttention(d, config.num_heads, config.ffn_dim, **common)
    self.factorized = nnx.data(factorized)
    return common

  def _build_pnf(self, config: config_dict.ConfigDict, layout: BatchLayout, rngs: nnx.Rngs,
                 pnf_column_masks) -> None:
    """The PnF fusion when `config.pnf.enabled` (else None)."""
    pnf = None
    if config.pnf.enabled:
      agent_mask, scene_mask = _checked_masks(pnf_column_masks, layout)
      pnf = PnfFusion(config.d_model, agent_mask, scene_mask,
                      gain=config.pnf.gain, gain_hidden_dim=config.pnf.gain_hidden_dim,
                      initial_gain=config.pnf.initial_gain, use_agent=config.pnf.agent,
                      use_scene=config.pnf.scene, answer_dropout=config.pnf.answer_dropout,
                      embed_fan_in=(config.pnf.embed_fan_in_agent,
                                    config.pnf.embed_fan_in_scene),
                      rngs=rngs, cpu_kernels=cpu.enabled(config.cpu_kernels))
    self.pnf = nnx.data(pnf)

  def pnf_opening(self, batch: Batch) -> dict[str, jax.Array]:
    """`PnfFusion.opening` on the batch's answers ({} without PnF): the gates' opening."""
    if self.pnf is None:
      return {}
    return self.pnf.opening(batch.mllm.agent_multihot, batch.mllm.scene_multihot)

  def encode(self, batch: Batch, *, deterministic: bool) -> jax.Array:
    """The scene encoding [B*T, M, D] that the decoder reads (PnF scene offset included)."""
    agents = flatten_targets(batch.agents)
    agent_offset = None
    if self.pnf is not None:
      agent_offset = self.pnf.agent_offset(flatten_targets(batch.mllm.agent_multihot),
                                           agents.features.dtype, deterministic=deterministic)
    groups = self.tokenizer(agents, flatten_targets(batch.roadgraph),
                            flatten_targets(batch.traffic_lights), agent_offset)
    if self.factorized is not None:
      agent_group = groups[0]
      groups[0] = agent_group._replace(tokens=self.factorized(
          agent_group.tokens, agent_group.valid, deterministic=deterministic))
    if self.late_fusion:
      encoding = self.encoder(groups, deterministic=deterministic)
    else:
      encoding = self.encoder(*concatenated(groups), deterministic=deterministic)
    if self.pnf is not None:
      scene = self.pnf.scene_offset(flatten_targets(batch.mllm.scene_multihot),
                                    encoding.dtype, deterministic=deterministic)  # [E, D]
      if scene is not None:
        encoding = encoding + scene[:, None, :]
    return encoding


def _checked_masks(masks, layout: BatchLayout) -> tuple[np.ndarray, np.ndarray]:
  """The PnF column masks, checked against the batch's multi-hot widths."""
  if masks is None and layout.agent_multihot_dim == layout.scene_multihot_dim == 0:
    masks = (np.zeros(0), np.zeros(0))  # batches without multi-hots: nothing to mask
  if masks is None:
    raise ValueError("model.pnf.enabled: pass pnf_column_masks, the columns of the enabled "
                     "reasoning groups (pnf_jax.mllm.vocab.column_masks(config.pnf.groups))")
  agent, scene = (np.asarray(m, np.float32) for m in masks)
  for name, mask, width in (("agent_multihot_dim", agent, layout.agent_multihot_dim),
                            ("scene_multihot_dim", scene, layout.scene_multihot_dim)):
    if len(mask) != width:
      raise ValueError(f"BatchLayout.{name}={width} but the PnF column mask has {len(mask)} "
                       "columns: the sidecars were built with another vocabulary (rebuild them "
                       "with the current one)")
  return agent, scene
