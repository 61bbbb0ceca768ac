"""Tiny hand-built scenes in the op's layout for the rule-by-rule tests (test helper)."""

from __future__ import annotations

import numpy as np

from pnf_jax.metrics import womd

RECORDED: list[dict] = []  # every scene evaluated, for cross-checking against the official op


def track(x0=0.0, y0=0.0, heading=0.0, speed=10.0, length=4.0, width=2.0, yaw_rate=0.0):
  """[91,7] GT of an agent at (x0, y0) at the current step (index 10), constant speed/turn."""
  gt = np.zeros((91, 7), np.float64)
  x, y = x0, y0
  h = heading
  # Integrate forward from the current step and backward for the history.
  for t in range(10, 91):
    h = heading + yaw_rate * (t - 10) * 0.1
    if t > 10:
      x, y = x + 0.1 * speed * np.cos(h), y + 0.1 * speed * np.sin(h)
    gt[t] = (x, y, length, width, h, speed * np.cos(h), speed * np.sin(h))
  for t in range(9, -1, -1):
    gt[t] = gt[t + 1]
    gt[t, 0] -= 0.1 * speed * np.cos(heading)
    gt[t, 1] -= 0.1 * speed * np.sin(heading)
  return gt.astype(np.float32)


def future_2hz(gt):
  """[91,7] -> the GT positions the 16 prediction steps are compared with. [16,2]."""
  return gt[15::5, :2].copy()


def scene(tracks, preds, scores=None, groups=None, types=None, valid=None, object_id=None,
          scenario_id=None, mask=None):
  """Op inputs for one scenario (B=1).

  Args:
    tracks: list of [91,7] GT arrays. preds: [M,K,N,16,2] predictions.
    scores: [M,K] (default uniform). groups: [M,N] agent columns (default m -> m).
    types: [A] object types (default vehicles). valid: [A,91] (default all True).
  """
  gt = np.stack(tracks)[None].astype(np.float32)
  preds = np.asarray(preds, np.float32)
  m, k, n = preds.shape[:3]
  scores = np.full((m, k), 1.0 / k, np.float32) if scores is None else np.asarray(scores)
  groups = np.arange(m)[:, None] if groups is None else np.asarray(groups)
  types = np.ones(len(tracks), np.int64) if types is None else np.asarray(types)
  valid = np.ones(gt.shape[1:3], bool) if valid is None else np.asarray(valid)
  out = {"prediction_trajectory": preds[None], "prediction_score": scores[None].astype(np.float32),
         "ground_truth_trajectory": gt, "ground_truth_is_valid": valid[None],
         "prediction_ground_truth_indices": groups[None].astype(np.int64),
         "prediction_ground_truth_indices_mask": (np.ones(groups.shape, bool) if mask is None
                                                  else np.asarray(mask))[None],
         "object_type": types[None].astype(np.int64)}
  if object_id is not None:
    out["object_id"] = np.asarray(object_id)[None]
  if scenario_id is not None:
    out["scenario_id"] = np.asarray(scenario_id)
  return out


def stack_scenes(*scenes):
  """Concatenates single-scenario inputs along the batch axis (same shapes required)."""
  return {k: np.concatenate([s[k] for s in scenes]) for k in scenes[0]}


def metrics(inputs):
  """`womd.motion_metrics` on op inputs, recording them for the official cross-check."""
  RECORDED.append({k: np.asarray(v) for k, v in inputs.items()})
  return womd.motion_metrics(**inputs)
