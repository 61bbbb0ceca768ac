"""The hardest-split analysis: the scenarios where a reference run does worst.

As in the paper: the top 10% of scenarios by the baseline's minADE, and every run's official
metrics on exactly that subset, with relative deltas against the baseline.
"""

from __future__ import annotations

import math

import numpy as np

from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator


def hardest_scenarios(reference: MotionMetricsAccumulator, fraction: float = 0.1,
                      metric: str = "minADE") -> list[str]:
  """Ids of the ceil(fraction * S) scenarios with the highest per-scenario `metric`.

  The per-scenario value is the mean over the 3 horizons of the scenario's pooled group
  metric (`MotionMetricsAccumulator.per_scenario`, "<metric>_mean"). Scenarios without a
  value are never selected; ties break by scenario id so the split is deterministic.
  """
  if not 0 < fraction <= 1:
    raise ValueError(f"fraction must be in (0, 1], got {fraction}")
  table = reference.per_scenario()
  values = table[f"{metric}_mean"]
  ids = table["scenario_id"]
  ok = np.nonzero(~np.isnan(values))[0]
  count = math.ceil(fraction * len(ok))
  order = sorted(ok, key=lambda i: (-values[i], ids[i]))
  return [ids[i] for i in order[:count]]


def hardest_split_results(runs: dict[str, MotionMetricsAccumulator], reference: str,
                          fraction: float = 0.1, metric: str = "minADE"
                          ) -> tuple[list[str], dict[str, dict]]:
  """(the hardest scenario ids by `reference`, {run: its result dict on them}).

  Every run must contain those scenarios (same evaluation set).
  """
  subset = hardest_scenarios(runs[reference], fraction, metric)
  results = {}
  for name, acc in runs.items():
    missing = set(subset) - set(acc.scenario_ids)
    if missing:
      raise ValueError(f"run {name!r} lacks {len(missing)} of the hardest scenarios")
    results[name] = acc.result(subset)
  return subset, results
