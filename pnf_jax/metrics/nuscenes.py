"""nuScenes prediction-challenge metrics as the devkit defines them (METRICS.md part B).

MinADEK / MinFDEK / MissRateTopK_2 with k in k_to_report (1, 5, 10), computed in float64
over all 12 points (6 s at 2 Hz, no validity mask), averaged over agents (RowMean).
OffRoadRate needs the maps and is not provided.
"""

from __future__ import annotations

from typing import Sequence

import collections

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


def per_agent_metrics(predictions, probabilities, ground_truth,
                      ks: Sequence[int] = (1, 5, 10)) -> dict[str, np.ndarray]:
  """Each agent's term of the devkit's metrics: {"MinADEK_k": [B], "MinFDEK_k": [B],
  "MissRateTopK_2_k": [B] (0/1)} float64 for each k (see `prediction_metrics`)."""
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
  m = pred.shape[1]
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
    out[f"MinADEK_{k}"] = run_ade[:, j]
    out[f"MinFDEK_{k}"] = run_fde[:, j]
    out[f"MissRateTopK_2_{k}"] = run_miss[:, j].astype(np.float64)
  return out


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
  values = per_agent_metrics(predictions, probabilities, ground_truth, ks)
  return {k: float(np.mean(v)) if v.size else float("nan") for k, v in values.items()}


# Names of the paper's table (minADE_k, minFDE_k, MissRate@2m_k) for the devkit's keys.
PAPER_NAMES = {"MinADEK": "minADE", "MinFDEK": "minFDE", "MissRateTopK_2": "MissRate_2m"}
# The paper's columns (devkit key, label), then the devkit's K = 10.
PAPER_COLUMNS = (("MinADEK_1", "minADE_1"), ("MinADEK_5", "minADE_5"), ("MinFDEK_1", "minFDE_1"),
                 ("MinFDEK_5", "minFDE_5"), ("MissRateTopK_2_5", "MissRate@2m_5"),
                 ("MinADEK_10", "minADE_10"), ("MinFDEK_10", "minFDE_10"),
                 ("MissRateTopK_2_10", "MissRate@2m_10"))


class PredictionAccumulator:
  """Pools the predictions of many batches: the devkit's metrics over all of them, their
  standard errors, and the challenge's JSON.

  Each prediction is one challenge instance: its token "<instance>_<sample>", the modes in the
  global frame, their probabilities and its float64 ground truth.
  """

  def __init__(self):
    self._tokens: list[str] = []
    self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

  def add(self, tokens: Sequence[str], predictions, probabilities, ground_truth) -> None:
    """tokens [E]; predictions [E,M,12,2]; probabilities [E,M]; ground_truth [E,12,2]."""
    pred = np.asarray(predictions, np.float64)
    if len(tokens) != len(pred):
      raise ValueError(f"{len(tokens)} tokens for {len(pred)} predictions")
    self._tokens.extend(tokens)
    self._parts.append((pred, np.asarray(probabilities, np.float64),
                        np.asarray(ground_truth, np.float64)))

  @property
  def tokens(self) -> list[str]:
    return list(self._tokens)

  def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(predictions [E,M,12,2], probabilities [E,M], ground_truth [E,12,2]) of every add."""
    if not self._parts:
      return np.zeros((0, 1, 12, 2)), np.zeros((0, 1)), np.zeros((0, 12, 2))
    return tuple(np.concatenate(p) for p in zip(*self._parts))

  def result(self, ks: Sequence[int] = (1, 5, 10)) -> dict[str, float]:
    """`prediction_metrics` of everything added, and each one's standard error as
    `<key>_stderr` (a mean over agents: sd(ddof=1) / sqrt(E); NaN below 2 agents); duplicate
    tokens are refused."""
    repeated = [t for t, n in collections.Counter(self._tokens).items() if n > 1]
    if repeated:
      raise ValueError(f"challenge tokens predicted twice, e.g. {sorted(repeated)[:3]}")
    values = per_agent_metrics(*self.arrays(), ks=ks)
    out = {k: float(np.mean(v)) if v.size else float("nan") for k, v in values.items()}
    out.update({f"{k}_stderr": float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size >= 2
                else float("nan") for k, v in values.items()})
    return out

  def challenge_json(self) -> list[dict]:
    """The predictions in the challenge's format (`nuscenes.eval.prediction.data_classes.
    Prediction.serialize`): instance, sample, prediction [M][12][2], probabilities [M]."""
    pred, prob, _ = self.arrays()
    out = []
    for token, p, q in zip(self._tokens, pred, prob):
      instance, _, sample = token.partition("_")
      out.append({"instance": instance, "sample": sample, "prediction": p.tolist(),
                  "probabilities": q.tolist()})
    return out

  def save(self, path) -> None:
    """Writes the pooled predictions as an .npz to `path` (a path or a binary file)."""
    pred, prob, gt = self.arrays()
    np.savez(path, tokens=np.asarray(self._tokens, dtype=str), predictions=pred,
             probabilities=prob, ground_truth=gt)

  @classmethod
  def load(cls, path: str) -> "PredictionAccumulator":
    with np.load(path) as z:
      acc = cls()
      if len(z["tokens"]):
        acc.add([str(t) for t in z["tokens"]], z["predictions"], z["probabilities"],
                z["ground_truth"])
      return acc


def paper_table(metrics: dict[str, float], title: str = "") -> str:
  """The paper's nuScenes table (minADE_1/5, minFDE_1/5, MissRate@2m_5, and K=10) in Markdown,
  from `prediction_metrics`' keys (and their `_stderr`, when present)."""
  columns = [(k, name) for k, name in PAPER_COLUMNS if k in metrics]

  def cell(k):
    se = metrics.get(f"{k}_stderr")
    return f"{metrics[k]:.4f}" + (f" ± {se:.4f}" if se is not None and np.isfinite(se) else "")

  lines = ([f"### {title}", ""] if title else []) + [
      "| " + " | ".join(name for _, name in columns) + " |",
      "|" + "---:|" * len(columns),
      "| " + " | ".join(cell(k) for k, _ in columns) + " |"]
  return "\n".join(lines) + "\n"
