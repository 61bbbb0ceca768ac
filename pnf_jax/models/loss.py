"""Winner-takes-all GMM loss: bivariate Gaussian NLL of the winning mode + mode cross-entropy;
and MotionLM's next-token cross-entropy (`token_loss`).

The winner is the mode whose trajectory is closest ("closest_trajectory") or the mode whose
intention point is nearest the final position ("intention_point", MTR; needs intention points).

Shapes: B scenarios, T targets, K modes, F future steps. A target counts when it is a real
target in a real scenario with at least one valid future step; steps count when valid.
Every division is by a clamped count and every padded value is replaced before use, so the
loss and its gradient are finite on any valid batch (one valid step, all-padding rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from ml_collections import config_dict

from pnf_jax.data.batch import Batch
from pnf_jax.models.outputs import Prediction, TokenLogits


def step_weights(batch: Batch) -> jax.Array:
  """[B,T,F] float32: 1 on the future steps that are supervised."""
  targets = batch.targets
  valid = (targets.future_valid & targets.valid[..., None] & batch.scenario_valid[:, None, None])
  return valid.astype(jnp.float32)


def mode_displacements(means: jax.Array, future_xy: jax.Array, weights: jax.Array) -> jax.Array:
  """[B,T,K] float32: each mode's mean displacement (metres) over the weighted steps, without
  gradient. means [B,T,K,F,2], future_xy [B,T,F,2], weights [B,T,F]."""
  diff = jax.lax.stop_gradient(means) - future_xy[:, :, None]
  dist = jnp.sqrt(jnp.sum(jnp.square(diff), axis=-1) + 1e-12)  # [B,T,K,F]
  count = jnp.maximum(jnp.sum(weights, axis=-1), 1.0)[:, :, None]
  return jnp.sum(dist * weights[:, :, None], axis=-1) / count


MODE_ASSIGNMENTS = ("closest_trajectory", "intention_point")


def nearest_point_mode(points: jax.Array, future_xy: jax.Array, weights: jax.Array,
                       fallback: jax.Array) -> jax.Array:
  """[B,T] int32: the mode whose intention point is nearest the final position (MTR), or
  `fallback` [B,T] for targets whose last future step is not supervised.

  points [B,T,K,2], future_xy [B,T,F,2], weights [B,T,F].
  """
  d2 = jnp.sum(jnp.square(points - future_xy[:, :, None, -1]), axis=-1)  # [B,T,K]
  return jnp.where(weights[..., -1] > 0, jnp.argmin(d2, axis=-1), fallback)


def winning_mode(prediction: Prediction, displacement: jax.Array, future_xy: jax.Array,
                 weights: jax.Array, assignment: str) -> jax.Array:
  """[B,T] int32: the mode trained on each target (`loss.mode_assignment`): the one with the
  smallest `displacement` [B,T,K] (`mode_displacements`), or the nearest intention point."""
  if assignment not in MODE_ASSIGNMENTS:
    raise ValueError(f"loss.mode_assignment={assignment!r}: expected one of {MODE_ASSIGNMENTS}")
  winner = jnp.argmin(displacement, axis=-1)
  if assignment == "closest_trajectory":
    return winner
  if prediction.intention_points is None:
    raise ValueError("loss.mode_assignment='intention_point' needs a decoder with intention "
                     "points (model.decoder.intention_points='kmeans')")
  return nearest_point_mode(prediction.intention_points.astype(jnp.float32), future_xy,
                            weights, winner)


def gaussian_nll(gmm_step: jax.Array, target_xy: jax.Array, config: config_dict.ConfigDict):
  """Bivariate normal NLL (without the constant log 2 pi) per step, with the usual clipping.

  gmm_step [...,5], target_xy [...,2] -> [...]. log sigma is clipped to
  [log_std_min, log_std_max] and rho to [-rho_limit, rho_limit].
  """
  dx = target_xy[..., 0] - gmm_step[..., 0]
  dy = target_xy[..., 1] - gmm_step[..., 1]
  log_sx = jnp.clip(gmm_step[..., 2], config.log_std_min, config.log_std_max)
  log_sy = jnp.clip(gmm_step[..., 3], config.log_std_min, config.log_std_max)
  rho = jnp.clip(gmm_step[..., 4], -config.rho_limit, config.rho_limit)
  one_minus_rho2 = 1.0 - jnp.square(rho)
  ux = dx * jnp.exp(-log_sx)
  uy = dy * jnp.exp(-log_sy)
  quad = (jnp.square(ux) + jnp.square(uy) - 2.0 * rho * ux * uy) / (2.0 * one_minus_rho2)
  return log_sx + log_sy + 0.5 * jnp.log(one_minus_rho2) + quad


NUM_TYPES = 3  # WOMD state/type 1 vehicle, 2 pedestrian, 3 cyclist


def type_weight(target_type: jax.Array, type_weights) -> jax.Array:
  """[B,T] float32: `loss.type_weights` [vehicle, pedestrian, cyclist] looked up per target
  (types outside 1..3, e.g. 0 on padding, get weight 1)."""
  weights = tuple(float(w) for w in type_weights)
  if len(weights) != NUM_TYPES or min(weights) < 0 or max(weights) <= 0:
    raise ValueError(f"loss.type_weights={list(weights)}: expected {NUM_TYPES} non-negative "
                     "weights (vehicle, pedestrian, cyclist), not all 0")
  # Indexed by WOMD type 0 (unset) .. 4 (other): only types 1-3 are weighted.
  table = jnp.asarray((1.0,) + weights + (1.0,), jnp.float32)
  return table[jnp.clip(target_type, 0, NUM_TYPES + 1)]


def compute_loss(prediction: Prediction, batch: Batch,
                 loss_config: config_dict.ConfigDict) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Returns (scalar loss, metrics) averaged over the counted targets (the loss weighted by
  `loss.type_weights`, the metrics not).

  loss = regression_weight * NLL + classification_weight * CE(logits, winner), with the winner
  chosen by `loss.mode_assignment` (`winning_mode`) and NLL the winner's bivariate NLL
  averaged (nll_reduction "mean") or summed ("sum") over its valid steps.
  Metrics: loss, nll, classification, min_ade / min_fde (of the winning mode, metres),
  num_targets.
  """
  weights = step_weights(batch)  # [B,T,F]
  future_xy = jnp.where(weights[..., None] > 0, batch.targets.future_xy, 0.0)
  target_weight = (jnp.sum(weights, axis=-1) > 0).astype(jnp.float32)  # [B,T]
  num_targets = jnp.sum(target_weight)
  denom = jnp.maximum(num_targets, 1.0)

  gmm = prediction.gmm.astype(jnp.float32)
  displacement = mode_displacements(gmm[..., :2], future_xy, weights)  # [B,T,K]
  winner = winning_mode(prediction, displacement, future_xy, weights,
                        loss_config.mode_assignment)  # [B,T]
  best = jnp.take_along_axis(gmm, winner[:, :, None, None, None], axis=2)[:, :, 0]  # [B,T,F,5]
  nll = jnp.sum(gaussian_nll(best, future_xy, loss_config) * weights, axis=-1)  # [B,T]
  if loss_config.nll_reduction == "mean":
    nll = nll / jnp.maximum(jnp.sum(weights, axis=-1), 1.0)
  elif loss_config.nll_reduction != "sum":
    raise ValueError(f"loss.nll_reduction={loss_config.nll_reduction!r}: expected 'mean' or 'sum'")

  logits = prediction.mode_logits.astype(jnp.float32)
  log_probs = jax.nn.log_softmax(logits, axis=-1)
  if loss_config.classification_target == "winner":
    ce = -jnp.take_along_axis(log_probs, winner[..., None], axis=-1)[..., 0]  # [B,T]
  elif loss_config.classification_target == "soft":
    # Modes near the winner share its label: softmax(-displacement / temperature).
    soft = jax.nn.softmax(-displacement / loss_config.soft_target_temperature_m, axis=-1)
    ce = -jnp.sum(soft * log_probs, axis=-1)
  else:
    raise ValueError(f"loss.classification_target={loss_config.classification_target!r}: "
                     "expected 'winner' or 'soft'")

  per_target = loss_config.regression_weight * nll + loss_config.classification_weight * ce
  weighted = target_weight * type_weight(batch.targets.type, loss_config.type_weights)
  loss = jnp.sum(per_target * weighted) / jnp.maximum(jnp.sum(weighted), 1e-6)

  err = jnp.sqrt(jnp.sum(jnp.square(jax.lax.stop_gradient(best[..., :2]) - future_xy), -1)
                 + 1e-12) * weights  # [B,T,F]
  ade = jnp.sum(err, -1) / jnp.maximum(jnp.sum(weights, -1), 1.0)
  # FDE at the last valid step of each target.
  last = jnp.argmax(weights * jnp.arange(1, weights.shape[-1] + 1), axis=-1)
  fde = jnp.take_along_axis(err, last[..., None], axis=-1)[..., 0]
  metrics = {
      "loss": loss,
      "nll": jnp.sum(nll * target_weight) / denom,
      "classification": jnp.sum(ce * target_weight) / denom,
      "min_ade": jnp.sum(ade * target_weight) / denom,
      "min_fde": jnp.sum(fde * target_weight) / denom,
      "num_targets": num_targets,
  }
  return loss, metrics


def token_loss(output: TokenLogits, batch: Batch,
               loss_config: config_dict.ConfigDict) -> tuple[jax.Array, dict[str, jax.Array]]:
  """MotionLM's loss: the cross-entropy of each ground-truth action, averaged over a target's
  steps with a known true position, then over the counted targets weighted by
  `loss.type_weights` (as `compute_loss`). Metrics: loss, token_nll (unweighted mean per
  target), token_accuracy (over the counted steps), num_targets."""
  targets = batch.targets
  weights = (output.valid & targets.valid[..., None, None]
             & batch.scenario_valid[:, None, None, None]).astype(jnp.float32)  # [B,T,N,S]
  log_probs = jax.nn.log_softmax(output.logits.astype(jnp.float32), axis=-1)
  nll = -jnp.take_along_axis(log_probs, output.tokens[..., None], axis=-1)[..., 0]
  steps = jnp.sum(weights, axis=(2, 3))  # [B,T]
  per_target = jnp.sum(nll * weights, axis=(2, 3)) / jnp.maximum(steps, 1.0)
  target_weight = (steps > 0).astype(jnp.float32)
  weighted = target_weight * type_weight(targets.type, loss_config.type_weights)
  loss = jnp.sum(per_target * weighted) / jnp.maximum(jnp.sum(weighted), 1e-6)
  num_targets = jnp.sum(target_weight)
  hits = (jnp.argmax(log_probs, axis=-1) == output.tokens).astype(jnp.float32)
  metrics = {
      "loss": loss,
      "token_nll": jnp.sum(per_target * target_weight) / jnp.maximum(num_targets, 1.0),
      "token_accuracy": jnp.sum(hits * weights) / jnp.maximum(jnp.sum(weights), 1.0),
      "num_targets": num_targets,
  }
  return loss, metrics
