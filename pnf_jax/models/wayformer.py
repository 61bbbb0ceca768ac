"""Wayformer (latent-query encoder; early, late or factorized fusion) with a GMM decoder and PnF.

Precision follows the inputs and parameters: the train/eval steps cast both to the compute
dtype (`pnf_jax.train.step`); softmax, the output heads and the loss run in float32.

Flow per target: the scene encoding (`pnf_jax.models.scene_encoder`: tokens + PnF agent
offsets -> latent encoder(s) -> + PnF scene offset) -> GMM decoder. B scenarios of T targets
are run as E = B*T independent examples.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import Batch, BatchLayout, flatten_targets
from pnf_jax.data.womd_spec import NUM_AGENT_TYPES
from pnf_jax.models.decoder import GmmDecoder
from pnf_jax.models.intention_points import check_kind
from pnf_jax.models.outputs import Prediction
from pnf_jax.models.scene_encoder import SceneEncoderModel
from pnf_jax.models.trajectory_prior import apply_prior, check_growth, check_prior


class Wayformer(SceneEncoderModel):
  """`model(batch, deterministic=...) -> Prediction` in each target's frame; `forecast(batch)`
  is the same at inference."""

  def __init__(self, config: config_dict.ConfigDict, layout: BatchLayout, *, rngs: nnx.Rngs,
               intention_points=None, pnf_column_masks=None):
    """intention_points: [C,K,2] anchors when `config.decoder.intention_points` is not "none"
    (None there: zeros, to be restored from a checkpoint). pnf_column_masks: (agent [D_a],
    scene [D_s]) columns PnF keeps (`pnf_jax.mllm.vocab.column_masks(config.pnf.groups)`);
    needed when `config.pnf.enabled`."""
    common = self._build_encoder(config, layout, rngs)
    check_kind(config.decoder.intention_points)
    if config.decoder.intention_points == "none":
      intention_points = None
    elif intention_points is None:
      intention_points = jnp.zeros((NUM_AGENT_TYPES, config.decoder.num_modes, 2), jnp.float32)
    self.decoder = GmmDecoder(config.d_model, config.num_heads, config.ffn_dim,
                              config.decoder.num_modes, config.decoder.num_layers,
                              layout.num_future, **common, intention_points=intention_points)
    check_prior(config.decoder.trajectory_prior)
    self.trajectory_prior = config.decoder.trajectory_prior
    self.offset_scale_m = float(config.decoder.offset_scale_m)
    check_growth(config.decoder.offset_growth)
    self.offset_growth = config.decoder.offset_growth
    self.step_seconds = float(layout.timing.step_seconds)
    self._build_pnf(config, layout, rngs, pnf_column_masks)

  def __call__(self, batch: Batch, *, deterministic: bool) -> Prediction:
    b, t = batch.targets.valid.shape
    gmm, logits, points = self.decoder(self.encode(batch, deterministic=deterministic),
                                       batch.targets.type.reshape(b * t),
                                       deterministic=deterministic)
    # The target's velocity at the current step: slot 0, last history step.
    velocity = flatten_targets(batch.agents).velocity[:, 0, -1]  # [E,2]
    gmm = apply_prior(gmm, velocity, self.trajectory_prior, self.offset_scale_m,
                      self.offset_growth, self.step_seconds)
    return Prediction(gmm=gmm.reshape((b, t) + gmm.shape[1:]),
                      mode_logits=logits.reshape(b, t, -1),
                      intention_points=None if points is None else points.reshape(
                          (b, t) + points.shape[1:]))

  def forecast(self, batch: Batch) -> Prediction:
    """The inference-time prediction (no dropout)."""
    return self(batch, deterministic=True)

