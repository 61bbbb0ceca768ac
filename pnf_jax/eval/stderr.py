"""Standard errors of the headline WOMD metrics over scenarios (the paper's uncertainty table).

The official numbers are pooled over groups, and mAP is not a mean of per-scenario values, so
the standard error is estimated with the delete-a-group jackknife over scenarios: split the
scenarios into J random blocks, recompute every metric without each block, and take
SE = sqrt((J - 1) / J * sum_j (theta_j - mean(theta))^2). For a plain mean this reproduces
the usual std / sqrt(n) up to block noise; it works the same for mAP and soft mAP.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from pnf_jax.metrics.womd_accumulator import MotionMetricsAccumulator


def jackknife(ids, statistic: Callable[[list], dict[Any, float]], num_blocks: int = 20,
              seed: int = 0) -> dict[Any, float]:
  """Delete-a-block jackknife SE of each value of `statistic(kept scenario ids)`.

  Raises ValueError with fewer than 2 scenarios.
  """
  ids = np.array(list(ids), dtype=object)
  j = min(num_blocks, len(ids))
  if j < 2:
    raise ValueError("standard errors need at least 2 scenarios")
  block = np.random.default_rng(seed).permutation(len(ids)) % j
  thetas = [statistic(ids[block != b].tolist()) for b in range(j)]
  out = {}
  for key in thetas[0]:
    values = np.array([t[key] for t in thetas], np.float64)
    out[key] = float(np.sqrt((j - 1) / j * np.sum((values - values.mean()) ** 2)))
  return out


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
  def statistic(keep):
    res = acc.result(keep)
    return {(name, metric): v for name in breakdowns for metric, v in res[name].items()}

  flat = jackknife(acc.scenario_ids, statistic, num_blocks, seed)
  out: dict[str, dict[str, float]] = {name: {} for name in breakdowns}
  for (name, metric), se in flat.items():
    out[name][metric] = se
  return out


def paired_difference_stderr(base: MotionMetricsAccumulator, other: MotionMetricsAccumulator,
                             metrics: tuple[str, ...], num_blocks: int = 20,
                             seed: int = 0) -> dict[str, float]:
  """Jackknife SE of (other - base) of each leaderboard metric, over their shared scenarios.

  Both runs are evaluated on the same scenarios, so the per-block differences cancel most of
  the scenario-to-scenario variance that dominates each run's own standard error. NaN for
  fewer than 2 shared scenarios.
  """
  ids = sorted(set(base.scenario_ids) & set(other.scenario_ids))
  if len(ids) < 2:
    return {k: float("nan") for k in metrics}

  def statistic(keep):
    lb_base, lb_other = base.result(keep)["leaderboard"], other.result(keep)["leaderboard"]
    return {k: lb_other[k] - lb_base[k] for k in metrics}

  return jackknife(ids, statistic, num_blocks, seed)
