"""From K GMM modes to the N (=6) scored trajectories, jittable and vectorised over targets.

Shapes: B scenarios, T targets, K modes, N output modes, F future steps.

Methods (`agg_config.method`):
  nms: greedy non-maximum suppression on mode endpoints (MTR-style): repeatedly take the most
    probable mode not yet suppressed and suppress every mode whose endpoint lies within
    `nms_threshold` metres of it; when fewer than N survive, the most probable suppressed
    modes fill the remaining slots. Each selected mode is then scored by the probability mass
    of the modes whose endpoints are closest to it, so scores sum to 1 and a cluster of
    similar modes carries its total weight.
  multipath: MultiPath++-style aggregation: the NMS selection seeds N centroids, refined by
    `multipath_iterations` rounds of probability-weighted k-means in trajectory space
    (centroid = weighted mean of its member trajectories, score = member mass).
Outputs are sorted by score, highest first.

MotionLM's sampled rollouts are aggregated by `rollout_modes` (NMS-seeded k-means on their
endpoints, each mode scored by its share of the rollouts).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from ml_collections import config_dict

from pnf_jax.models.outputs import Prediction

METHODS = ("nms", "multipath")


def nms_select(endpoints: jax.Array, probs: jax.Array, num_output: int,
               threshold: float) -> jax.Array:
  """Greedy NMS. endpoints [E,K,2], probs [E,K] -> selected mode indices [E,N]."""
  k = probs.shape[-1]
  dist = jnp.linalg.norm(endpoints[:, :, None] - endpoints[:, None], axis=-1)  # [E,K,K]
  near = dist < threshold
  selected = jnp.zeros(probs.shape, bool)
  suppressed = jnp.zeros(probs.shape, bool)
  picks = []
  for _ in range(num_output):  # N is small (6): unrolled
    # Available modes first (by probability), then suppressed ones, never a repeat.
    key = jnp.where(selected, -3.0, jnp.where(suppressed, probs - 2.0, probs))
    j = jnp.argmax(key, axis=-1)  # [E]
    onehot = jax.nn.one_hot(j, k, dtype=bool)
    selected = selected | onehot
    suppressed = suppressed | jnp.take_along_axis(near, j[:, None, None], axis=1)[:, 0]
    picks.append(j)
  return jnp.stack(picks, axis=-1)


def _assign(points: jax.Array, centers: jax.Array) -> jax.Array:
  """Nearest center per point. points [E,K,D], centers [E,N,D] -> one-hot [E,K,N] float."""
  d2 = jnp.sum(jnp.square(points[:, :, None] - centers[:, None]), axis=-1)
  return jax.nn.one_hot(jnp.argmin(d2, axis=-1), centers.shape[1], dtype=points.dtype)


def check_method(method: str) -> None:
  """Raises ValueError unless `method` is one of METHODS (called when a run is set up, so a
  misspelt method fails before training rather than at the first evaluation)."""
  if method not in METHODS:
    raise ValueError(f"unknown aggregation method {method!r}; expected one of {METHODS}")


def aggregate_modes(prediction: Prediction,
                    agg_config: config_dict.ConfigDict) -> tuple[jax.Array, jax.Array]:
  """Returns (trajectories [B,T,N,F,2], scores [B,T,N]) in the target frame, scores summing to 1."""
  method = agg_config.method
  check_method(method)
  means = prediction.gmm[..., :2].astype(jnp.float32)  # [B,T,K,F,2]
  b, t, k, f, _ = means.shape
  n = agg_config.num_output_modes
  if k < n:
    raise ValueError(f"the model predicts {k} modes, fewer than the {n} to output")
  means = means.reshape(b * t, k, f, 2)
  probs = jax.nn.softmax(
      prediction.mode_logits.astype(jnp.float32).reshape(b * t, k) / agg_config.temperature, -1)

  endpoints = means[:, :, -1]
  picks = nms_select(endpoints, probs, n, agg_config.nms_threshold)  # [E,N]
  centers = jnp.take_along_axis(means, picks[:, :, None, None], axis=1)  # [E,N,F,2]
  if method == "nms":
    members = _assign(endpoints, centers[:, :, -1]) * probs[..., None]  # [E,K,N]
  else:
    flat = means.reshape(b * t, k, f * 2)
    c = centers.reshape(b * t, n, f * 2)
    for _ in range(agg_config.multipath_iterations):
      members = _assign(flat, c) * probs[..., None]
      mass = jnp.sum(members, axis=1)  # [E,N]
      refit = jnp.einsum("ekn,ekd->end", members, flat) / jnp.maximum(mass, 1e-12)[..., None]
      c = jnp.where(mass[..., None] > 0, refit, c)  # an emptied cluster keeps its centroid
    members = _assign(flat, c) * probs[..., None]
    centers = c.reshape(b * t, n, f, 2)
  scores = jnp.sum(members, axis=1)  # [E,N]
  order = jnp.argsort(-scores, axis=-1)
  scores = jnp.take_along_axis(scores, order, axis=-1)
  centers = jnp.take_along_axis(centers, order[:, :, None, None], axis=1)
  return centers.reshape(b, t, n, f, 2), scores.reshape(b, t, n)


def rollout_modes(paths: jax.Array, num_modes: int, threshold: float,
                  iterations: int) -> tuple[jax.Array, jax.Array]:
  """Sampled rollouts -> scored modes: paths [E,R,F,2] -> (modes [E,N,F,2], mass [E,N]).

  Seeds: greedy NMS on the endpoints, each rollout ranked by the share of rollouts ending
  within `threshold` metres of it (dense regions first). Then `iterations` rounds of k-means
  on the endpoints (an emptied cluster keeps its centre). A mode is the mean of its member
  rollouts (an empty one: its seed rollout) and its score the members' share, so scores sum
  to 1. Sorted by score, highest first.
  """
  e, r = paths.shape[:2]
  if r < num_modes:
    raise ValueError(f"{r} rollouts cannot make {num_modes} modes")
  paths = paths.astype(jnp.float32)
  endpoints = paths[:, :, -1]  # [E,R,2]
  dist = jnp.linalg.norm(endpoints[:, :, None] - endpoints[:, None], axis=-1)  # [E,R,R]
  density = jnp.mean((dist < threshold).astype(jnp.float32), axis=-1)
  seeds = nms_select(endpoints, density, num_modes, threshold)  # [E,N]
  centers = jnp.take_along_axis(endpoints, seeds[:, :, None], axis=1)  # [E,N,2]
  for _ in range(iterations):
    members = _assign(endpoints, centers)  # [E,R,N]
    count = jnp.sum(members, axis=1)
    refit = jnp.einsum("ern,erd->end", members, endpoints) / jnp.maximum(count, 1.0)[..., None]
    centers = jnp.where(count[..., None] > 0, refit, centers)
  members = _assign(endpoints, centers)
  count = jnp.sum(members, axis=1)  # [E,N]
  means = jnp.einsum("ern,erfd->enfd", members, paths) / jnp.maximum(count, 1.0)[..., None, None]
  seed_paths = jnp.take_along_axis(paths, seeds[:, :, None, None], axis=1)
  modes = jnp.where(count[..., None, None] > 0, means, seed_paths)
  mass = count / r
  order = jnp.argsort(-mass, axis=-1)
  return (jnp.take_along_axis(modes, order[:, :, None, None], axis=1),
          jnp.take_along_axis(mass, order, axis=-1))


def scored_modes(prediction: Prediction) -> tuple[jax.Array, jax.Array]:
  """(trajectories [B,T,K,F,2], scores [B,T,K]) of a prediction whose modes are already the
  output modes (MotionLM's `forecast`): its means, and softmax of its logits."""
  return (prediction.gmm[..., :2].astype(jnp.float32),
          jax.nn.softmax(prediction.mode_logits.astype(jnp.float32), axis=-1))
