"""nuScenes prediction-challenge metrics as the devkit defines them (METRICS.md part B).

MinADEK / MinFDEK / MissRateTopK_2 with k in k_to_report (1, 5, 10), computed in float64
over all 12 points (6 s at 2 Hz, no validity mask), averaged over agents (RowMean).
OffRoadRate needs the maps and is not provided.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

MISS_TOLERANCE_M = 2.0
MAX_MODES = 25


def ranked_modes(probabilities: np.ndarray) -> np.ndarray:
  """[B,M] -> [B,M] mode indices, most probable first, as `flip(argsort(p))` ranks them.

  The devkit calls numpy's default argsort, so equal probabilities go to the *higher* mode
  index first wherever that sort is stable (always for up to 16 modes). For more modes with
  tied probabilities the default introsort's tie order differs between numpy versions (1.24
  and 2.4 disagree), so no fixed rule reproduces "the devkit"; a stable sort keeps the
  documented rule and makes the result deterministic.
  """
  return np.flip(np.argsort(probabilities, axis=-1, kind="stable"), axis=-1)


def prediction_metrics(predictions, probabilities, ground_truth,
                       ks: Sequence[int] = (1, 5, 10)) -> dict[str, float]:
  """The devkit's prediction metrics over B agents.

  Args:
    predictions: [B,M,12,2] global-frame modes (M <= 25).
    probabilities: [B,M] mode scores, used only for ranking (never normalised).
    ground_truth: [B,12,2].
    ks: the top-k values to report; k > M uses all modes.

  Returns:
    {"MinADEK_k": ..., "MinFDEK_k": ..., "MissRateTopK_2_k": ...} for each k, as floats.
  """
  pred = np.asarray(predictions, np.float64)
  prob = np.asarray(probabilities, np.float64)
  gt = np.asarray(ground_truth, np.float64)
  if pred.ndim != 4 or pred.shape[-1] != 2 or gt.shape != (pred.shape[0],) + pred.shape[2:]:
    raise ValueError(f"predictions [B,M,T,2] and ground_truth [B,T,2] expected, found "
                     f"{pred.shape} and {gt.shape}")
  if prob.shape != pred.shape[:2]:
    raise ValueError(f"probabilities must be {pred.shape[:2]}, found {prob.shape}")
  if pred.shape[1] > MAX_MODES:
    raise ValueError(f"the devkit rejects more than {MAX_MODES} modes, found {pred.shape[1]}")
  if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(prob)) and np.all(np.isfinite(gt))):
    raise ValueError("predictions, probabilities and ground_truth must be finite")
  b, m = pred.shape[:2]
  dist = np.linalg.norm(pred - gt[:, None], axis=-1)  # [B,M,T]
  order = ranked_modes(prob)
  ade = np.take_along_axis(dist.mean(axis=-1), order, axis=1)
  fde = np.take_along_axis(dist[..., -1], order, axis=1)
  miss = np.take_along_axis(dist.max(axis=-1) >= MISS_TOLERANCE_M, order, axis=1)
  run_ade, run_fde = np.minimum.accumulate(ade, axis=1), np.minimum.accumulate(fde, axis=1)
  run_miss = np.logical_and.accumulate(miss, axis=1)
  out = {}
  for k in ks:
    j = min(k, m) - 1
    out[f"MinADEK_{k}"] = float(np.mean(run_ade[:, j])) if b else float("nan")
    out[f"MinFDEK_{k}"] = float(np.mean(run_fde[:, j])) if b else float("nan")
    out[f"MissRateTopK_2_{k}"] = float(np.mean(run_miss[:, j])) if b else float("nan")
  return out
