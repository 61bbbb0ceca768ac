"""Standard errors of the headline WOMD metrics over scenarios (the paper's uncertainty table).

The official numbers are pooled over groups, and mAP is not a mean of per-scenario values, so
the standard error is estimated with the delete-a-group jackknife over scenarios: split the
scenarios into J random blocks, recompute every metric without each block, and take
SE = sqrt((J - 1) / J * sum_j (theta_j - mean(theta))^2). For a plain mean this reproduces
the usual std / sqrt(n) up to block noise; it works the same for mAP and soft mAP.
"""

from __future__ import annotations

import numpy as np

from pnf_jax.metrics.womd_accumulator import MotionMetricsAccumulator


def jackknife_standard_errors(acc: MotionMetricsAccumulator, num_blocks: int = 20,
                              seed: int = 0, breakdowns: tuple[str, ...] = ("leaderboard",)
                              ) -> dict[str, dict[str, float]]:
  """{breakdown: {metric: standard error}} for the accumulator's scenarios.

  Args:
    acc: the run's accumulated records.
    num_blocks: J, the number of jackknife blocks (capped at the number of scenarios).
    seed: the block assignment's seed (fixed, so reruns agree).
    breakdowns: result keys to report, e.g. ("leaderboard", "TYPE_VEHICLE_15").
  """
  ids = np.array(acc.scenario_ids, dtype=object)
  j = min(num_blocks, len(ids))
  if j < 2:
    raise ValueError("standard errors need at least 2 scenarios")
  block = np.random.default_rng(seed).permutation(len(ids)) % j
  thetas = []
  for b in range(j):
    res = acc.result(ids[block != b].tolist())
    thetas.append({name: res[name] for name in breakdowns})
  out = {}
  for name in breakdowns:
    out[name] = {}
    for metric in thetas[0][name]:
      values = np.array([t[name][metric] for t in thetas], np.float64)
      out[name][metric] = float(np.sqrt((j - 1) / j * np.sum((values - values.mean()) ** 2)))
  return out
