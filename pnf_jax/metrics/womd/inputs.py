"""Checks and host-side normalisation of inputs in the official `MotionMetrics` op's layout.

The op turns its tensors into scenarios with a few rules that are not array arithmetic
(shared/notes/METRICS.md A1): rows sharing a scenario id become one scenario, predicted
slots are resolved to tracks through object ids, and a slot whose agent has no valid state
silently falls back to the scenario's first valid track. `prepare_inputs` applies them once
on the host, so the per-batch arithmetic (`groups.group_records`) is plain gathers that
`jax.jit` can compile.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from pnf_jax.metrics.womd import config as cfg


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class MotionInputs:
  """Op-layout inputs after `prepare_inputs`: one row per scenario, slots resolved.

  Attributes:
    prediction_trajectory: [B,M,K,N,16,2] float32, global frame, 2 Hz (0.5 s ... 8 s).
    prediction_score: [B,M,K] float32.
    ground_truth_trajectory: [B,A,91,7] float32 (x, y, length, width, heading, vx, vy).
    ground_truth_is_valid: [B,A,91] bool.
    track_index: [B,M,N] int32, the agent column each predicted slot is evaluated against
      (after the op's id resolution); 0 where the slot is masked.
    slot_mask: [B,M,N] bool, prediction_ground_truth_indices_mask.
    object_type: [B,A] int32.
    object_id: [B,A] int64.
  """
  prediction_trajectory: Any
  prediction_score: Any
  ground_truth_trajectory: Any
  ground_truth_is_valid: Any
  track_index: Any
  slot_mask: Any
  object_type: Any
  object_id: Any


def _check_shapes(pred, score, gt, gt_valid, idx, mask, otype, oid, sid, config):
  b, m, k, n, s, two = pred.shape if pred.ndim == 6 else (None,) * 6
  if pred.ndim != 6 or two != 2:
    raise ValueError(f"prediction_trajectory must be [B,M,K,N,S,2], found {pred.shape}")
  if s != config.num_prediction_steps:
    raise ValueError(f"prediction_trajectory has {s} steps; the op needs "
                     f"{config.num_prediction_steps} (2 Hz, 0.5 s to 8 s)")
  if k < 1:
    raise ValueError("prediction_trajectory needs at least one mode (K >= 1)")
  if gt.ndim != 4 or gt.shape[0] != b or gt.shape[2:] != (config.num_track_steps, 7):
    raise ValueError(f"ground_truth_trajectory must be [B,A,{config.num_track_steps},7], "
                     f"found {gt.shape}")
  a = gt.shape[1]
  expect = {"prediction_score": (score, (b, m, k)),
            "ground_truth_is_valid": (gt_valid, gt.shape[:3]),
            "prediction_ground_truth_indices": (idx, (b, m, n)),
            "prediction_ground_truth_indices_mask": (mask, (b, m, n)),
            "object_type": (otype, (b, a)), "object_id": (oid, (b, a)), "scenario_id": (sid, (b,))}
  for name, (arr, shape) in expect.items():
    if tuple(arr.shape) != tuple(shape):
      raise ValueError(f"{name} must have shape {shape}, found {arr.shape}")
  if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(score))):
    raise ValueError("prediction_trajectory / prediction_score contain NaN or inf")
  if otype.size and (otype.min() < 0 or otype.max() > 4):
    raise ValueError("object_type must be in 0..4 (UNSET, VEHICLE, PEDESTRIAN, CYCLIST, OTHER)")
  used = idx[mask]
  if used.size and (used.min() < 0 or used.max() >= a):
    raise ValueError(f"prediction_ground_truth_indices must be in [0, {a}) where masked")


def _merge_rows(rows: list[int], arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Concatenates batch rows of one scenario along the agent and group axes (op's merge)."""
  a = arrays["gt"].shape[1]
  out = {}
  for key in ("gt", "gt_valid", "otype", "oid"):
    out[key] = np.concatenate([arrays[key][r] for r in rows], axis=0)[None]
  for key in ("pred", "score", "mask"):
    out[key] = np.concatenate([arrays[key][r] for r in rows], axis=0)[None]
  # Agent columns of the j-th row move to j*A + column.
  out["idx"] = np.concatenate([arrays["idx"][r] + j * a for j, r in enumerate(rows)],
                              axis=0)[None]
  return out


def resolve_tracks(xp, idx, mask, gt_valid, oid):
  """The agent column the op evaluates each predicted slot against. [B,M,N] int32.

  The op maps slot -> track by column (a column with no valid state silently maps to the
  scenario's first valid track), then looks the track up again by *object id* in a map
  filled from all predicted slots in order, so the last predicted slot with that id wins.
  Array-generic (numpy or jax.numpy).
  """
  b, m, n = idx.shape
  has_state = xp.any(gt_valid, axis=-1)  # [B,A]
  first_valid = xp.argmax(has_state, axis=1)  # [B]
  idx = xp.where(mask, idx, 0)
  col = xp.where(xp.take_along_axis(has_state, idx.reshape(b, -1), axis=1).reshape(b, m, n),
                 idx, first_valid[:, None, None])
  flat = col.reshape(b, m * n)
  ids = xp.take_along_axis(oid, flat, axis=1)  # [B,S]
  flat_mask = mask.reshape(b, m * n)
  same = (ids[:, :, None] == ids[:, None, :]) & flat_mask[:, None, :]  # [B,S,S']
  last = (m * n - 1) - xp.argmax(same[:, :, ::-1], axis=2)  # last slot with the same id
  resolved = xp.take_along_axis(flat, last, axis=1)
  return xp.where(flat_mask, resolved, 0).reshape(b, m, n).astype(xp.int32)


def resolve_inputs(xp, prediction_trajectory, prediction_score, ground_truth_trajectory,
                   ground_truth_is_valid, prediction_ground_truth_indices,
                   prediction_ground_truth_indices_mask, object_type, object_id
                   ) -> MotionInputs:
  """Op-layout arrays (one row per scenario) -> MotionInputs; jittable with xp=jax.numpy.

  Unlike `prepare_inputs` this neither validates nor merges rows that share a scenario id.
  """
  mask = prediction_ground_truth_indices_mask.astype(bool)
  gt_valid = ground_truth_is_valid.astype(bool)
  track = resolve_tracks(xp, prediction_ground_truth_indices, mask, gt_valid, object_id)
  return MotionInputs(
      prediction_trajectory=prediction_trajectory.astype(xp.float32),
      prediction_score=prediction_score.astype(xp.float32),
      ground_truth_trajectory=ground_truth_trajectory.astype(xp.float32),
      ground_truth_is_valid=gt_valid, track_index=track, slot_mask=mask,
      object_type=object_type.astype(xp.int32), object_id=object_id)


def prepare_inputs(prediction_trajectory, prediction_score, ground_truth_trajectory,
                   ground_truth_is_valid, prediction_ground_truth_indices,
                   prediction_ground_truth_indices_mask, object_type, object_id=None,
                   scenario_id=None, config: cfg.MotionMetricsConfig | None = None
                   ) -> tuple[MotionInputs, list[str]]:
  """Validates op-layout arrays and applies the op's scenario rules (host side, numpy).

  Where the op would kill the process with a CHECK failure (bad shapes, object type outside
  0..4, an index out of range) this raises ValueError. NaN or inf predictions are also
  rejected: the op's comparisons would silently drop them.

  Returns:
    (inputs with one row per distinct scenario id in first-seen order, those scenario ids).
  """
  config = config or cfg.challenge_config()
  pred = np.asarray(prediction_trajectory, np.float32)
  score = np.asarray(prediction_score, np.float32)
  gt = np.asarray(ground_truth_trajectory, np.float32)
  gt_valid = np.asarray(ground_truth_is_valid).astype(bool)
  idx = np.asarray(prediction_ground_truth_indices).astype(np.int64)
  mask = np.asarray(prediction_ground_truth_indices_mask).astype(bool)
  otype = np.asarray(object_type).astype(np.int64)
  b, a = gt.shape[0], gt.shape[1] if gt.ndim == 4 else 0
  oid = (np.broadcast_to(np.arange(a, dtype=np.int64), (b, a)) if object_id is None
         else np.asarray(object_id).astype(np.int64))
  sid = (np.array([str(i) for i in range(b)], dtype=object) if scenario_id is None
         else np.array([s.decode() if isinstance(s, bytes) else str(s)
                        for s in np.asarray(scenario_id).reshape(-1)], dtype=object))
  _check_shapes(pred, score, gt, gt_valid, idx, mask, otype, oid, sid, config)

  arrays = {"pred": pred, "score": score, "gt": gt, "gt_valid": gt_valid, "idx": idx,
            "mask": mask, "otype": otype, "oid": oid}
  order: dict[str, list[int]] = {}
  for row, s in enumerate(sid):
    order.setdefault(s, []).append(row)
  if any(len(rows) > 1 for rows in order.values()):
    arrays = _merge_duplicate_scenarios(order, arrays)
  has_state = arrays["gt_valid"].any(axis=-1)
  if np.any(arrays["mask"].any(axis=(1, 2)) & ~has_state.any(axis=1)):
    # The op fails a CHECK here (its fallback track index 0 does not exist).
    raise ValueError("a scenario with predictions has no agent with any valid state")
  inputs = resolve_inputs(np, arrays["pred"], arrays["score"], arrays["gt"], arrays["gt_valid"],
                          arrays["idx"], arrays["mask"], arrays["otype"], arrays["oid"])
  return inputs, list(order)


def _merge_duplicate_scenarios(order: dict[str, list[int]], arrays):
  """Rows with the same scenario id -> one row, padded to the largest merged A and M."""
  merged = [_merge_rows(rows, arrays) for rows in order.values()]
  max_a = max(x["gt"].shape[1] for x in merged)
  max_m = max(x["pred"].shape[1] for x in merged)
  out: dict[str, list[np.ndarray]] = {k: [] for k in arrays}
  for x in merged:
    pad_a, pad_m = max_a - x["gt"].shape[1], max_m - x["pred"].shape[1]
    for key in ("gt", "gt_valid", "otype", "oid"):
      width = [(0, 0)] * x[key].ndim
      width[1] = (0, pad_a)
      out[key].append(np.pad(x[key], width))
    for key in ("pred", "score", "mask", "idx"):
      width = [(0, 0)] * x[key].ndim
      width[1] = (0, pad_m)
      out[key].append(np.pad(x[key], width))
  return {k: np.concatenate(v, axis=0) for k, v in out.items()}

