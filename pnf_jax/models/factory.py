"""`create_model(model_config, layout, rngs=...)`: the one place a model is built from a config,
with the loss and the output modes that go with it (`loss_fn`, `output_modes_fn`)."""

from __future__ import annotations

import functools
from typing import Any, Callable

from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import BatchLayout
from pnf_jax.models import aggregation, loss
from pnf_jax.models.motionlm import MotionLM, check_sampling
from pnf_jax.models.wayformer import Wayformer

MODELS = {"wayformer": Wayformer, "motionlm": MotionLM}


def _check_name(model_config: config_dict.ConfigDict) -> None:
  if model_config.name not in MODELS:
    raise ValueError(f"unknown model {model_config.name!r}; expected one of {tuple(MODELS)}")


def create_model(model_config: config_dict.ConfigDict, layout: BatchLayout, *,
                 rngs: nnx.Rngs, intention_points=None, pnf_column_masks=None) -> nnx.Module:
  """Builds the model named by `model_config.name` for batches of `layout`.

  intention_points: the Wayformer decoder's [C,K,2] anchors when
  `model_config.decoder.intention_points` is "kmeans" (`pnf_jax.models.intention_points`);
  None gives zeros, for a checkpoint to fill.
  pnf_column_masks: (agent [D_a], scene [D_s]) multi-hot columns that PnF keeps, from
  `pnf_jax.mllm.vocab.column_masks(model_config.pnf.groups)`; needed when PnF is enabled.

  Use it functionally: `graphdef, state = nnx.split(model)` and `nnx.merge` inside a plain
  `jax.jit` step. Dropout draws from `rngs.dropout` when present (else `rngs.default`); its
  counter lives in the split state, so a train step returns the updated non-Param state too.
  `model(batch, deterministic=...)` is the training output (`loss_fn` scores it);
  `model.forecast(batch)` the inference `Prediction` (`output_modes_fn` scores its modes).
  """
  _check_name(model_config)
  return MODELS[model_config.name](model_config, layout, rngs=rngs,
                                   intention_points=intention_points,
                                   pnf_column_masks=pnf_column_masks)


def check_config(model_config: config_dict.ConfigDict) -> None:
  """Raises ValueError on settings the model would reject only later (at the first eval)."""
  _check_name(model_config)
  if model_config.name == "wayformer":
    aggregation.check_method(model_config.aggregation.method)
  else:
    check_sampling(model_config)


def uses_intention_points(model_config: config_dict.ConfigDict) -> bool:
  """Whether the model's decoder is anchored on intention points fitted on the train split."""
  return (model_config.name == "wayformer"
          and model_config.decoder.intention_points != "none")


def loss_fn(model_config: config_dict.ConfigDict) -> Callable[[Any, Any], tuple]:
  """(training output, batch) -> (scalar loss, metrics) for the model's training output."""
  _check_name(model_config)
  if model_config.name == "wayformer":
    return functools.partial(loss.compute_loss, loss_config=model_config.loss)
  return functools.partial(loss.token_loss, loss_config=model_config.loss)


def output_modes_fn(model_config: config_dict.ConfigDict) -> Callable[[Any], tuple]:
  """forecast Prediction -> (trajectories [B,T,N,F,2], scores [B,T,N]): Wayformer's K modes
  aggregated to N; MotionLM's forecast already holds its N modes."""
  _check_name(model_config)
  if model_config.name == "wayformer":
    return functools.partial(aggregation.aggregate_modes, agg_config=model_config.aggregation)
  return aggregation.scored_modes
