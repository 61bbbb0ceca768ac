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


def lead_curve_figure(points: Sequence[Mapping], title: str, x_label: str,
                      metrics: Sequence[str] = ("minADE", "mAP")):
  """A curve of leads over the baseline: one panel per metric, a point per entry.

  points: [{"x": number or a label (drawn right of the axis, e.g. ORACLE), "label": str,
  "per_seed": [lead of each seed] per metric as {metric: [...]}, "paired_stderr": {metric:
  mean paired standard error}}]. Each seed's lead is a small dot; the mean over seeds a line
  with the paired standard-error bar; 0 is the baseline.
  """
  from matplotlib import figure  # pylint: disable=g-import-not-at-top
  numeric = [p for p in points if isinstance(p["x"], (int, float))]
  numeric.sort(key=lambda p: p["x"])
  off_axis = [p for p in points if not isinstance(p["x"], (int, float))]
  xs = [float(p["x"]) for p in numeric]
  step = (max(xs) - min(xs)) / max(len(xs) - 1, 1) if len(xs) > 1 else 1.0
  off_x = [(max(xs) if xs else 0.0) + step * (i + 1) for i in range(len(off_axis))]
  fig = figure.Figure(figsize=(4.2 * len(metrics), 3.2))
  axes = fig.subplots(1, len(metrics), squeeze=False)[0]
  for ax, metric in zip(axes, metrics):
    for group, positions, colour, marker in ((numeric, xs, _COLOURS[1], "o"),
                                             (off_axis, off_x, _COLOURS[4], "s")):
      if not group:
        continue
      means = [float(np.mean(p["per_seed"][metric])) if p["per_seed"][metric] else np.nan
               for p in group]
      errors = [p["paired_stderr"][metric] for p in group]
      ax.errorbar(positions, means, yerr=errors, color=colour, marker=marker, capsize=3,
                  linestyle="-" if group is numeric else "none")
      for x, p in zip(positions, group):
        ax.scatter([x] * len(p["per_seed"][metric]), p["per_seed"][metric], s=9,
                   color=colour, alpha=0.45)
    ax.axhline(0.0, color=_COLOURS[0], linewidth=1)
    ticks = xs + off_x
    ax.set_xticks(ticks, [f"{x:g}" for x in xs] + [str(p["x"]) for p in off_axis], fontsize=8)
    ax.set_xlabel(x_label, fontsize=8)
    better = "lower" if metric in ("minADE", "minFDE", "MissRate") else "higher"
    ax.set_ylabel(f"{metric} lead over the baseline ({better} {metric} > 0)", fontsize=8)
    ax.grid(alpha=0.3)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  return fig


def lead_bars_figure(bars: Sequence[Mapping], title: str, metrics: Sequence[str] = ("minADE",
                                                                                  "mAP")):
  """Horizontal bars of leads over the baseline (the ablations): entries as
  `lead_curve_figure`'s, drawn by label; the bar is the mean over seeds, its error line the
  mean paired standard error, the dots every seed."""
  from matplotlib import figure  # pylint: disable=g-import-not-at-top
  fig = figure.Figure(figsize=(4.2 * len(metrics), 0.45 * len(bars) + 1.2))
  axes = fig.subplots(1, len(metrics), squeeze=False)[0]
  y = np.arange(len(bars))[::-1]
  for ax, metric in zip(axes, metrics):
    means = [float(np.mean(b["per_seed"][metric])) if b["per_seed"][metric] else np.nan
             for b in bars]
    ax.barh(y, means, xerr=[b["paired_stderr"][metric] for b in bars], capsize=2,
            color=_COLOURS[2], alpha=0.8)
    for yy, b in zip(y, bars):
      ax.scatter(b["per_seed"][metric], [yy] * len(b["per_seed"][metric]), s=9,
                 color="black", alpha=0.6, zorder=3)
    ax.axvline(0.0, color=_COLOURS[0], linewidth=1)
    ax.set_yticks(y, [b["label"] for b in bars], fontsize=8)
    ax.set_xlabel(f"{metric} lead over the baseline (> 0 better)", fontsize=8)
    ax.grid(axis="x", alpha=0.3)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  return fig


def gate_curve_figure(curves: Sequence[Mapping], title: str,
                      stats: Sequence[tuple[str, str]] = (("agent_gate", "agent |alpha|"),
                                                          ("scene_gate", "scene |alpha|"))):
  """The PnF gates' opening over training: one panel per statistic, a colour per entry.

  curves: [{"label": str, "per_seed": {seed: {"steps": [...], stat: [...]}}}]. Each seed a
  thin line; the mean over the seeds that logged a step a thick one.
  """
  from matplotlib import figure  # pylint: disable=g-import-not-at-top
  fig = figure.Figure(figsize=(4.2 * len(stats), 3.2))
  axes = fig.subplots(1, len(stats), squeeze=False)[0]
  for ax, (stat, name) in zip(axes, stats):
    for k, entry in enumerate(curves):
      colour = _COLOURS[(k + 1) % len(_COLOURS)]
      by_step: dict[int, list[float]] = {}
      for run in entry["per_seed"].values():
        ax.plot(run["steps"], run[stat], color=colour, alpha=0.35, linewidth=0.8)
        for step, value in zip(run["steps"], run[stat]):
          by_step.setdefault(step, []).append(value)
      steps = sorted(by_step)
      ax.plot(steps, [float(np.nanmean(by_step[t])) for t in steps], color=colour,
              linewidth=2, label=entry["label"])
    ax.set_xlabel("training step", fontsize=8)
    ax.set_ylabel(name, fontsize=8)
    ax.set_ylim(-0.02, 1.05)
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  return fig
