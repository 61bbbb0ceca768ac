"""Intention points: per agent type, K endpoint clusters of the training split (MTR's anchors).

With `decoder.intention_points = "kmeans"`, mode k of a target of type c is anchored on the
point P[c, k] (metres, the target frame, at the last future step):
  - its decoder query is the learned query k plus an embedding of P[c, k]
    (`pnf_jax.models.decoder.GmmDecoder`), so each mode has a fixed meaning from step 0;
  - with `loss.mode_assignment = "intention_point"` the mode that is trained on a target (its
    regression and its classification label) is the one whose point lies nearest the target's
    final position (`pnf_jax.models.loss`), a label that does not move while the modes train.
    With learned queries only, the label is the mode whose current trajectory is closest, which
    keeps changing early in training, and the mode probabilities hardly train in a short run.

The points are fitted once, at the start of a fresh run (`pnf_jax.train.train`), by k-means on the
final positions of the first targets of the training stream, and live in the model's
non-trainable state (`IntentionPoints`), so checkpoints, evaluation and prediction carry them.
With `decoder.intention_points_cache_dir` set, a fit is kept there (`cached`) and reused by
every fresh run with the same settings (the demo's baseline and +PnF runs, repeated runs).

Shapes: N endpoints, C = womd_spec.NUM_AGENT_TYPES types, K points per type.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable, Iterable

import jax.numpy as jnp
import numpy as np
from flax import nnx

from pnf_jax import file_lock
from pnf_jax.data import womd_spec
from pnf_jax.data.batch import Batch

KINDS = ("none", "kmeans")


class IntentionPoints(nnx.Variable):
  """[C,K,2] float32 anchors; not a Param, so the optimizer leaves them alone."""


def check_kind(kind: str) -> None:
  if kind not in KINDS:
    raise ValueError(f"unknown decoder.intention_points {kind!r}; expected one of {KINDS}")


def final_positions(batch: Batch) -> tuple[np.ndarray, np.ndarray]:
  """(endpoints [N,2], types [N]) of the batch's real targets whose last future step is valid."""
  targets = batch.targets
  valid = np.asarray(targets.future_valid)[..., -1] & np.asarray(targets.valid)
  valid &= np.asarray(batch.scenario_valid)[:, None]
  xy = np.asarray(targets.future_xy)[..., -1, :][valid]
  return xy.astype(np.float64), np.asarray(targets.type)[valid].astype(np.int64)


def kmeans(points: np.ndarray, k: int, *, seed: int, iterations: int = 50) -> np.ndarray:
  """[N,2] -> [k,2] Lloyd's k-means from a k-means++ start; repeats points when N < k."""
  if len(points) == 0:
    raise ValueError("kmeans: no points")
  rng = np.random.default_rng(seed)
  if len(points) <= k:  # too few to cluster: every point is a centre, the rest repeat
    return points[np.arange(k) % len(points)].astype(np.float32)
  centres = [points[rng.integers(len(points))]]
  d2 = np.sum((points - centres[0]) ** 2, -1)  # to the nearest centre so far
  for _ in range(1, k):
    total = d2.sum()
    centres.append(points[rng.choice(len(points), p=d2 / total)] if total > 0
                   else points[rng.integers(len(points))])
    d2 = np.minimum(d2, np.sum((points - centres[-1]) ** 2, -1))
  centres = np.asarray(centres)
  for _ in range(iterations):
    label = np.argmin(np.sum((points[:, None] - centres[None]) ** 2, -1), axis=1)
    moved = centres.copy()
    for j in range(k):
      members = points[label == j]
      if len(members):
        moved[j] = members.mean(axis=0)
    if np.allclose(moved, centres):
      break
    centres = moved
  return centres.astype(np.float32)


def fit(endpoints: np.ndarray, types: np.ndarray, k: int, *, seed: int = 0,
        min_per_type: int = 0) -> np.ndarray:
  """[C,K,2]: k-means per agent type; a type with fewer than max(k, min_per_type) endpoints
  (cyclists in a small split, "unset", "other") gets the clusters of all types pooled."""
  pooled = kmeans(endpoints, k, seed=seed)
  out = np.broadcast_to(pooled, (womd_spec.NUM_AGENT_TYPES, k, 2)).copy()
  for c in range(womd_spec.NUM_AGENT_TYPES):
    own = endpoints[types == c]
    if len(own) >= max(k, min_per_type):
      out[c] = kmeans(own, k, seed=seed + c + 1)
  return out


def fit_from_batches(batches: Iterable[Batch], k: int, *, num_endpoints: int,
                     seed: int = 0) -> tuple[np.ndarray, int]:
  """Fits on the first `num_endpoints` valid final positions of `batches`.

  Returns (points [C,K,2], endpoints used). Raises ValueError if the stream has none.
  """
  xys, types, n = [], [], 0
  for batch in batches:
    xy, t = final_positions(batch)
    xys.append(xy)
    types.append(t)
    n += len(xy)
    if n >= num_endpoints:
      break
  if n == 0:
    raise ValueError("intention points: the training stream has no target with a valid final "
                     "future step to fit them on")
  xy, t = np.concatenate(xys)[:num_endpoints], np.concatenate(types)[:num_endpoints]
  return fit(xy, t, k, seed=seed, min_per_type=4 * k), len(xy)


def cached(cache_dir: str, settings: dict[str, Any], k: int,
           fit_points: Callable[[], np.ndarray]) -> tuple[np.ndarray, bool]:
  """`fit_points()` -> [C,K,2] once per `settings`, kept in cache_dir (returns points, hit).

  `settings` must name everything the fit depends on (files, sizes, seeds); its digest names
  the file. Written through a temporary file and a rename, so a killed run leaves a whole file
  or none; an unreadable file, or one of the wrong shape or with non-finite values, is
  refitted. Runs that ask at once (the demo's side-by-side runs) fit once: a lock beside the
  file makes the others wait for that fit, then read it.
  """
  digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()
  path = os.path.join(cache_dir, f"intention_points_{digest[:16]}.npy")
  shape = (womd_spec.NUM_AGENT_TYPES, k, 2)
  os.makedirs(cache_dir, exist_ok=True)
  with file_lock.exclusive(os.path.join(cache_dir, f".fit-{digest[:16]}.lock")):
    try:
      points = np.load(path)
      if points.shape == shape and np.isfinite(points).all():
        return points.astype(np.float32), True
    except (OSError, ValueError):  # none yet, or not a .npy array: fit it (again)
      pass
    points = np.asarray(fit_points(), np.float32)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
      np.save(f, points)
    os.replace(tmp, path)
  return points, False


def for_targets(points: jnp.ndarray, target_type: jnp.ndarray) -> jnp.ndarray:
  """points [C,K,2], target_type [E] (WOMD types) -> [E,K,2]; unknown types use type 0's."""
  c = points.shape[0]
  index = jnp.where((target_type >= 0) & (target_type < c), target_type, 0)
  return points[index]
