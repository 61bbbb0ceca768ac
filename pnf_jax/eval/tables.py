"""Comparison tables of several runs (baseline vs +PnF, ablations) as Markdown and JSON.

A table is built from official result dicts (`MotionMetricsAccumulator.result()`): one row per
run with the six headline metrics, optional standard errors, and a delta row per run in
percent of the baseline, like the paper's tables. Breakdowns by object type (mean over the 3
horizons) and by horizon (mean over the present types) come from the same dicts.
"""

from __future__ import annotations

import json
from typing import Mapping

import numpy as np

from pnf_jax.metrics.womd import config as cfg

LOWER_IS_BETTER = {"minADE": True, "minFDE": True, "MissRate": True, "OverlapRate": True,
                   "mAP": False, "SoftmAP": False}
LABELS = {"minADE": "minADE", "minFDE": "minFDE", "MissRate": "Miss Rate",
          "OverlapRate": "Overlap Rate", "mAP": "mAP", "SoftmAP": "soft-mAP"}


def relative_delta(value: float, base: float) -> float:
  """(value - base) / |base| in percent; NaN where the baseline is 0 or absent (-1)."""
  if base in (0.0, -1.0) or value == -1.0:
    return float("nan")
  return (value - base) / abs(base) * 100.0


def breakdown_rows(result: Mapping[str, Mapping[str, float]],
                   config: cfg.MotionMetricsConfig | None = None) -> dict[str, dict[str, float]]:
  """{"leaderboard", "VEHICLE", ..., "3s", "5s", "8s": {metric: value}} of one result dict."""
  config = config or cfg.challenge_config()
  # Prediction step s is (s + 1) / 2 seconds ahead: 5 -> 3s, 9 -> 5s, 15 -> 8s.
  steps = [(f"{(s.measurement_step + 1) / config.prediction_steps_per_second:g}s",
            s.measurement_step) for s in config.step_configurations]
  rows = {"leaderboard": dict(result["leaderboard"])}
  for type_name, _ in cfg.REPORTED_TYPES:
    vals = [result[f"TYPE_{type_name}_{m}"] for _, m in steps]
    rows[type_name] = {k: (-1.0 if any(v[k] == -1.0 for v in vals) else
                           float(np.mean([v[k] for v in vals]))) for k in cfg.METRIC_NAMES}
  for label, m in steps:
    present = [result[f"TYPE_{t}_{m}"] for t, _ in cfg.REPORTED_TYPES
               if result[f"TYPE_{t}_{m}"]["minADE"] != -1.0]
    rows[label] = {k: (float(np.mean([v[k] for v in present])) if present else -1.0)
                   for k in cfg.METRIC_NAMES}
  return rows


def comparison(results: Mapping[str, Mapping], baseline: str, dataset: str,
               stderrs: Mapping[str, Mapping[str, float]] | None = None,
               title: str = "", metrics: tuple[str, ...] = cfg.METRIC_NAMES) -> dict:
  """The JSON-able comparison of runs (each a result dict) against `baseline`.

  Args:
    results: {run name: official result dict}; the baseline first in the output.
    baseline: the run deltas are relative to.
    dataset: what the numbers were computed on, printed with every table (for example
      "synthetic WOMD-format data" for the embedded demo set).
    stderrs: optional {run: {metric: standard error}} of the headline numbers.
    title: a caption.
  """
  if baseline not in results:
    raise ValueError(f"baseline {baseline!r} is not among the runs {list(results)}")
  names = [baseline] + [n for n in results if n != baseline]
  rows = {n: breakdown_rows(results[n]) for n in names}
  base = rows[baseline]
  deltas = {n: {group: {m: relative_delta(rows[n][group][m], base[group][m]) for m in metrics}
                for group in base} for n in names if n != baseline}
  return {"title": title, "dataset": dataset, "baseline": baseline, "metrics": list(metrics),
          "runs": names, "values": rows, "delta_percent": deltas,
          "stderr": {n: dict(stderrs[n]) for n in names if stderrs and n in stderrs}}


def _fmt(value: float) -> str:
  return "-" if value == -1.0 or np.isnan(value) else f"{value:.3f}"


def _fmt_delta(value: float, metric: str) -> str:
  if np.isnan(value):
    return "n/a"
  if value == 0:
    return "+0.00%"
  better = (value < 0) == LOWER_IS_BETTER[metric]
  return f"{value:+.2f}%" + (" (better)" if better else " (worse)")


def to_markdown(table: dict, groups: tuple[str, ...] = ("leaderboard",)) -> str:
  """Markdown of a `comparison`: one table per breakdown group (leaderboard, per type ...)."""
  metrics = table["metrics"]
  arrow = {m: "↓" if LOWER_IS_BETTER[m] else "↑" for m in metrics}
  head = "| Method | " + " | ".join(f"{LABELS[m]} ({arrow[m]})" for m in metrics) + " |"
  rule = "|---|" + "---|" * len(metrics)
  out = []
  if table["title"]:
    out.append(f"### {table['title']}")
  out.append(f"Data: {table['dataset']}. Deltas relative to {table['baseline']}.")
  for group in groups:
    out += ["", f"**{group}**", "", head, rule]
    for name in table["runs"]:
      vals = table["values"][name][group]
      out.append(f"| {name} | " + " | ".join(_fmt(vals[m]) for m in metrics) + " |")
      if group == "leaderboard" and name in table["stderr"]:
        se = table["stderr"][name]
        out.append("| ± std. err. | " + " | ".join(
            f"±{se[m]:.3f}" if m in se else "" for m in metrics) + " |")
    for name in table["runs"][1:]:
      d = table["delta_percent"][name][group]
      out.append(f"| Δ {name} | " + " | ".join(_fmt_delta(d[m], m) for m in metrics) + " |")
  return "\n".join(out) + "\n"


def to_json(table: dict) -> str:
  """JSON text of a `comparison` (NaN deltas become null)."""
  def clean(x):
    if isinstance(x, dict):
      return {k: clean(v) for k, v in x.items()}
    if isinstance(x, list):
      return [clean(v) for v in x]
    if isinstance(x, float) and np.isnan(x):
      return None
    return x
  return json.dumps(clean(table), indent=2, sort_keys=False)
