"""Standard errors of the headline WOMD metrics over scenarios (the paper's uncertainty table).

The official numbers are pooled over groups, and mAP is not a mean of per-scenario values, so
the standard error is the jackknife over scenarios, SE = sqrt((J - 1) / J * sum_j (theta_j -
mean(theta))^2), where theta_j is the metric recomputed without the j-th part:
- minADE, minFDE, MissRate, OverlapRate: the delete-one jackknife (J = the number of
  scenarios), in closed form (`MotionMetricsAccumulator.leave_one_out_means`). For a plain
  mean it is std / sqrt(n) exactly.
- mAP, SoftmAP: the delete-a-block jackknife, J random blocks of scenarios (each theta_j a full
  AP recomputation, all J in one pass: `MotionMetricsAccumulator.leave_block_out_aps`). Blocks
  are drawn over the sorted scenario ids, so the same scenarios give the same SE in any
  evaluation order.

The SE estimate is itself noisy, by about 1/sqrt(2(J - 1)) relative: a few dozen blocks move
it by a fifth from one block draw to the next. Hence the closed form where it exists, and 100
blocks for AP.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pnf_jax.metrics.womd.accumulator import AP_METRICS, MEAN_METRICS, MotionMetricsAccumulator

NUM_BLOCKS = 100


def _se(thetas: np.ndarray) -> float:
  """Jackknife SE of replicates [J] (J >= 2)."""
  j = thetas.shape[0]
  return float(np.sqrt((j - 1) / j * np.sum((thetas - thetas.mean()) ** 2)))


def _blocks(ids, num_blocks: int, seed: int) -> tuple[list, np.ndarray, int]:
  """(sorted unique ids, [n] block of each, J): J = min(num_blocks, n) random blocks.

  The blocks depend on the set of `ids`, not on their order. Raises ValueError with fewer
  than 2 scenarios.
  """
  ids = sorted(set(ids))
  j = min(num_blocks, len(ids))
  if j < 2:
    raise ValueError("standard errors need at least 2 scenarios")
  return ids, np.random.default_rng(seed).permutation(len(ids)) % j, j


def jackknife_standard_errors(acc: MotionMetricsAccumulator, num_blocks: int = NUM_BLOCKS,
                              seed: int = 0, breakdowns: tuple[str, ...] = ("leaderboard",)
                              ) -> dict[str, dict[str, float]]:
  """{breakdown: {metric: standard error}} for the accumulator's scenarios.

  Args:
    acc: the run's accumulated records.
    num_blocks: J for mAP and SoftmAP (capped at the number of scenarios); the mean metrics
      use the delete-one jackknife.
    seed: the block assignment's seed (fixed, so reruns agree).
    breakdowns: result keys to report, e.g. ("leaderboard", "TYPE_VEHICLE_15").
  """
  ap = acc.leave_block_out_aps(*_blocks(acc.scenario_ids, num_blocks, seed))  # >= 2 scenarios
  left_out = acc.leave_one_out_means(acc.scenario_ids)
  return {name: {**{m: _se(left_out[name][m]) for m in MEAN_METRICS},
                 **{m: _se(ap[name][m]) for m in AP_METRICS}} for name in breakdowns}


def breakdown_value(breakdowns: dict[str, dict[str, Any]], name: str, metric: str):
  """One metric of a `result()` or `leave_one_out_means()` dict (floats or [n] arrays alike).

  `name` is one of their keys ("leaderboard", "TYPE_VEHICLE_5") or an object type
  ("VEHICLE"): the mean over that type's horizons, as the leaderboard averages it.
  """
  if name in breakdowns:
    return breakdowns[name][metric]
  steps = [v[metric] for k, v in breakdowns.items() if k.startswith(f"TYPE_{name}_")]
  if not steps:
    raise KeyError(f"no breakdown {name!r} (a result key or a type such as VEHICLE)")
  return np.mean(steps, axis=0)


def paired_difference_stderrs(base: MotionMetricsAccumulator, other: MotionMetricsAccumulator,
                              metrics: tuple[str, ...], breakdowns: tuple[str, ...],
                              num_blocks: int = NUM_BLOCKS, seed: int = 0
                              ) -> dict[str, dict[str, float]]:
  """{breakdown: {metric: jackknife SE of (other - base)}} over the runs' shared scenarios.

  Both runs are evaluated on the same scenarios, so the differences of the replicates cancel
  most of the scenario-to-scenario variance that dominates each run's own standard error.
  Breakdowns as `breakdown_value` names them ("leaderboard", "VEHICLE", ...). Mean metrics:
  delete-one; mAP and SoftmAP: `num_blocks` blocks (one pass for all breakdowns). NaN for
  fewer than 2 shared scenarios.
  """
  ids = sorted(set(base.scenario_ids) & set(other.scenario_ids))
  if len(ids) < 2:
    return {b: {k: float("nan") for k in metrics} for b in breakdowns}
  out: dict[str, dict[str, float]] = {b: {} for b in breakdowns}
  means = [k for k in metrics if k in MEAN_METRICS]
  if means:
    lo_base, lo_other = base.leave_one_out_means(ids), other.leave_one_out_means(ids)
    for b in breakdowns:
      out[b].update({k: _se(breakdown_value(lo_other, b, k) - breakdown_value(lo_base, b, k))
                     for k in means})
  aps = [k for k in metrics if k not in MEAN_METRICS]
  if aps:
    unknown = set(aps) - set(AP_METRICS)
    if unknown:
      raise ValueError(f"no standard error for {sorted(unknown)}")
    blocks = _blocks(ids, num_blocks, seed)
    lb_base, lb_other = base.leave_block_out_aps(*blocks), other.leave_block_out_aps(*blocks)
    for b in breakdowns:
      out[b].update({k: _se(breakdown_value(lb_other, b, k) - breakdown_value(lb_base, b, k))
                     for k in aps})
  return {b: {k: out[b][k] for k in metrics} for b in breakdowns}


def paired_difference_stderr(base: MotionMetricsAccumulator, other: MotionMetricsAccumulator,
                             metrics: tuple[str, ...], num_blocks: int = NUM_BLOCKS,
                             seed: int = 0) -> dict[str, float]:
  """Jackknife SE of (other - base) of each leaderboard metric (`paired_difference_stderrs`)."""
  return paired_difference_stderrs(base, other, metrics, ("leaderboard",), num_blocks,
                                   seed)["leaderboard"]
