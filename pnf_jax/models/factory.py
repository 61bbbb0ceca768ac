"""`create_model(model_config, layout, rngs=...)`: the one place a model is built from a config."""

from __future__ import annotations

from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import BatchLayout
from pnf_jax.models.wayformer import Wayformer

MODELS = {"wayformer": Wayformer}


def create_model(model_config: config_dict.ConfigDict, layout: BatchLayout, *,
                 rngs: nnx.Rngs, intention_points=None, pnf_column_masks=None) -> nnx.Module:
  """Builds the model named by `model_config.name` for batches of `layout`.

  intention_points: the decoder's [C,K,2] anchors when `model_config.decoder.intention_points`
  is "kmeans" (`pnf_jax.models.intention_points`); None gives zeros, for a checkpoint to fill.
  pnf_column_masks: (agent [D_a], scene [D_s]) multi-hot columns that PnF keeps, from
  `pnf_jax.mllm.vocab.column_masks(model_config.pnf.groups)`; needed when PnF is enabled.

  Use it functionally: `graphdef, state = nnx.split(model)` and `nnx.merge` inside a plain
  `jax.jit` step. Dropout draws from `rngs.dropout` when present (else `rngs.default`); its
  counter lives in the split state, so a train step returns the updated non-Param state too.
  """
  if model_config.name not in MODELS:
    raise ValueError(f"unknown model {model_config.name!r}; expected one of {tuple(MODELS)}")
  return MODELS[model_config.name](model_config, layout, rngs=rngs,
                                   intention_points=intention_points,
                                   pnf_column_masks=pnf_column_masks)
