"""The comparison of runs as a chart: per object type and horizon, with standard-error bars.

One panel per metric; in each, a group of bars per (type, horizon) breakdown of the official
result dict (`TYPE_VEHICLE_5` is vehicles at 3 s, ...), one bar per run, the bar's error line
its jackknife standard error over scenarios (`pnf_jax.eval.stderr`). Breakdowns with no sample
(-1 in the result) are left out. Drawn on a bare matplotlib Figure (no pyplot, no backend
switch): it saves without a display and shows in a notebook as it is.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from pnf_jax.metrics.womd import config as cfg

METRICS = ("minADE", "minFDE", "MissRate", "mAP")
_COLOURS = ("#7f7f7f", "#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e")


def breakdowns(config: cfg.MotionMetricsConfig | None = None) -> list[tuple[str, str]]:
  """(result key, label) of every type x horizon breakdown, e.g. ("TYPE_VEHICLE_5",
  "vehicle 3s")."""
  config = config or cfg.challenge_config()
  out = []
  for type_name, _ in cfg.REPORTED_TYPES:
    for s in config.step_configurations:
      seconds = (s.measurement_step + 1) / config.prediction_steps_per_second
      out.append((f"TYPE_{type_name}_{s.measurement_step}", f"{type_name.lower()} {seconds:g}s"))
  return out


def comparison_bars(results: Mapping[str, Mapping], stderrs: Mapping[str, Mapping],
                    metrics: Sequence[str] = METRICS) -> dict[str, dict]:
  """The chart's numbers: {metric: {"labels": [...], "keys": [...], "values": {run: [...]},
  "errors": {run: [...]}}}, over the breakdowns every run has a sample of.

  results: {run: official result dict}; stderrs: {run: {breakdown key: {metric: se}}}.
  """
  out = {}
  for metric in metrics:
    keys, labels = [], []
    for key, label in breakdowns():
      if all(key in r and r[key][metric] != -1.0 for r in results.values()):
        keys.append(key)
        labels.append(label)
    out[metric] = {"keys": keys, "labels": labels,
                   "values": {n: [float(r[k][metric]) for k in keys] for n, r in results.items()},
                   "errors": {n: [float(stderrs[n][k][metric]) for k in keys] for n in results}}
  return out


def comparison_figure(results: Mapping[str, Mapping], stderrs: Mapping[str, Mapping],
                      title: str, metrics: Sequence[str] = METRICS):
  """A matplotlib Figure of `comparison_bars`, one panel per metric."""
  from matplotlib import figure  # pylint: disable=g-import-not-at-top
  bars = comparison_bars(results, stderrs, metrics)
  fig = figure.Figure(figsize=(10, 2.6 * len(metrics)))
  axes = fig.subplots(len(metrics), 1, squeeze=False)
  runs = list(results)
  width = 0.8 / len(runs)
  for ax, metric in zip(axes[:, 0], metrics):
    b = bars[metric]
    x = np.arange(len(b["keys"]))
    for i, run in enumerate(runs):
      ax.bar(x + (i - (len(runs) - 1) / 2) * width, b["values"][run], width,
             yerr=b["errors"][run], capsize=2, label=run, color=_COLOURS[i % len(_COLOURS)])
    ax.set_xticks(x, b["labels"], fontsize=8)
    ax.set_ylabel(metric)
    ax.grid(axis="y", alpha=0.3)
  axes[0, 0].legend(fontsize=8)
  axes[0, 0].set_title(title, fontsize=9)
  fig.tight_layout()
  return fig


def write_comparison(path: str, results: Mapping[str, Mapping], stderrs: Mapping[str, Mapping],
                     title: str, metrics: Sequence[str] = METRICS) -> str:
  """Writes the chart as a PNG at `path`; returns the path."""
  comparison_figure(results, stderrs, title, metrics).savefig(path, dpi=100)
  return path
