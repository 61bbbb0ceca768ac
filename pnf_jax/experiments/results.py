"""The suite's tables from its runs' metric records: every number, Markdown, figures.

Per row and seed: the leaderboard metrics on the runs' final split (test where the runs have
one), each run's jackknife standard error over scenarios, and against the table's baseline at
the same seed the relative delta, the lead (> 0: the row is better) and the paired standard
error of that lead. Over seeds: mean and standard deviation (ddof 1), every seed's value kept
in the JSON. The hardest split: the `fraction` of scenarios with the highest minADE of the
reference run (a baseline of its own seed, neither of the runs compared), Table 1's rows on
exactly those scenarios.
"""

from __future__ import annotations

import io
import json
import math
import os
from typing import Any, Mapping, Sequence

import numpy as np

from pnf_jax.eval import hardest as hardest_lib
from pnf_jax.eval import stderr, tables
from pnf_jax.experiments import runner, suites
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator
from pnf_jax.train import logs
from pnf_jax.train import run_files
from pnf_jax.viz import plots

METRICS = ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP")
LEAD_METRICS = ("minADE", "mAP")  # the figures' panels
GATE_STATS = ("agent_gate", "agent_offset", "scene_gate", "scene_offset")


def load_records(runs: Sequence[runner.PlannedRun]) -> dict[tuple[str, int], MotionMetricsAccumulator]:
  """{(row key, seed): the run's final records} of the finished runs."""
  out = {}
  for run in runs:
    if runner.finished(run):
      out[(run.row.key, run.seed)] = MotionMetricsAccumulator.load(logs.records_file(
          run.workdir, runner.records_tag(run.config), run.config.train.num_steps))
  return out


def lead(metric: str, base: float, value: float) -> float:
  """How much better `value` is than `base` (> 0 better), in the metric's units."""
  return base - value if tables.LOWER_IS_BETTER[metric] else value - base


def _mean_sd(values: Sequence[float]) -> tuple[float, float]:
  values = [v for v in values if not math.isnan(v)]
  if not values:
    return float("nan"), float("nan")
  return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else float("nan"))


def row_summary(row: suites.Row, base_key: str, seeds: Sequence[int],
                records: Mapping[tuple[str, int], MotionMetricsAccumulator],
                subset: Sequence[str] | None = None) -> dict[str, Any]:
  """One table row over the seeds both it and its baseline finished (on `subset` if given)."""
  is_base = row.key == base_key
  row_seeds = [row.seed] if row.seed is not None else list(seeds)
  done = [s for s in row_seeds if (row.key, s) in records and (base_key, s) in records]
  out: dict[str, Any] = {"row": row.key, "label": row.label, "baseline": base_key,
                         "is_baseline": is_base, "seeds": done, "per_seed": {}}
  for s in done:
    acc, base = records[(row.key, s)], records[(base_key, s)]
    if subset is not None:
      acc, base = acc.subset(subset), base.subset(subset)
    values = acc.result()["leaderboard"]
    seed_out = {"metrics": {m: float(values[m]) for m in METRICS},
                "stderr": {m: float(v) for m, v in
                           stderr.jackknife_standard_errors(acc)["leaderboard"].items()
                           if m in METRICS},
                "num_scenarios": len(acc.scenario_ids)}
    if not is_base:
      base_values = base.result()["leaderboard"]
      paired = stderr.paired_difference_stderr(base, acc, METRICS)
      seed_out["delta_percent"] = {m: tables.relative_delta(values[m], base_values[m])
                                   for m in METRICS}
      seed_out["lead"] = {m: lead(m, base_values[m], values[m]) for m in METRICS}
      seed_out["paired_stderr"] = {m: float(paired[m]) for m in METRICS}
    out["per_seed"][str(s)] = seed_out

  def over_seeds(field):
    return {m: _mean_sd([out["per_seed"][str(s)][field][m] for s in done]) for m in METRICS}

  if done:
    for field in ("metrics", "stderr") + (() if is_base else
                                          ("delta_percent", "lead", "paired_stderr")):
      stats = over_seeds(field)
      out[field] = {"mean": {m: v[0] for m, v in stats.items()},
                    "sd": {m: v[1] for m, v in stats.items()}}
  return out


def build(suite: suites.Suite, runs: Sequence[runner.PlannedRun], seeds: Sequence[int],
          hardest_fraction: float = 0.1) -> dict[str, Any]:
  """Every table of `suite` from the finished `runs` (JSON-able; NaN where a value is absent)."""
  records = load_records(runs)
  planned = {r.row.key for r in runs}
  out: dict[str, Any] = {"suite": suite.name, "seeds": list(seeds),
                         "missing": sorted(r.name for r in runs
                                           if (r.row.key, r.seed) not in records),
                         "tables": {}}
  summaries: dict[tuple[str, str], dict] = {}  # a row in several tables is summarised once

  def summary(row: suites.Row, base_key: str) -> dict:
    if (row.key, base_key) not in summaries:
      summaries[(row.key, base_key)] = row_summary(row, base_key, seeds, records)
    return dict(summaries[(row.key, base_key)])

  for table in suite.tables:
    rows = [suite.row(k) for k in table.rows if k in planned]
    entries = [summary(r, table.baseline_of(r.key)) for r in rows]
    if table.baseline in planned and table.baseline not in table.rows:
      entries.insert(0, summary(suite.row(table.baseline), table.baseline))
    x = dict(zip(table.rows, table.x)) if table.x else {}
    for e in entries:
      e["x"] = x.get(e["row"])
    out["tables"][table.key] = {"title": table.title, "kind": table.kind,
                                "x_label": table.x_label, "rows": entries}
  out["hardest"] = _hardest(suite, runs, seeds, records, hardest_fraction)
  out["gates"] = gate_summary(runs, gate_rows(suite))
  out["gate_curves"] = gate_curves(runs, gate_rows(suite))
  return out


def gate_rows(suite: suites.Suite) -> tuple[str, ...]:
  """The rows whose gates are measured: the gain ablation's."""
  return next((t.rows for t in suite.tables if t.key == "gain"), ())


def gate_summary(runs: Sequence[runner.PlannedRun], rows: Sequence[str]) -> list[dict]:
  """Per row of `rows` and kept checkpoint step: each gate statistic's mean and sd over the
  seeds whose `eval/gate_opening.json` exists (`runner.measure_gates`)."""
  measured = {key: {seed: v["checkpoints"] for seed, v in per_seed.items()}
              for key, per_seed in _gate_files(runs, rows).items()}
  out = []
  for key in rows:
    per_seed = measured.get(key, {})
    steps = sorted({int(s) for v in per_seed.values() for s in v})
    for step in steps:
      values = [v[str(step)] for v in per_seed.values() if str(step) in v]
      entry = {"row": key, "label": runs_label(runs, key), "step": step,
               "seeds": sorted(s for s, v in per_seed.items() if str(step) in v)}
      for stat in GATE_STATS:
        mean, sd = _mean_sd([v[stat] for v in values if stat in v])
        entry[stat] = {"mean": mean, "sd": sd}
      out.append(entry)
  return out


def _gate_files(runs: Sequence[runner.PlannedRun], rows: Sequence[str]) -> dict[str, dict]:
  """{row: {seed: its eval/gate_opening.json}} of the measured runs of `rows`."""
  measured: dict[str, dict[int, dict]] = {}
  for run in runs:
    path = runner.gate_opening_file(run)
    if run.row.key in rows and run_files.exists(path):
      measured.setdefault(run.row.key, {})[run.seed] = json.loads(run_files.read(path))
  return measured


def gate_curves(runs: Sequence[runner.PlannedRun], rows: Sequence[str]) -> list[dict]:
  """Per row of `rows` with a logged curve: {"row", "label", "per_seed": {seed: {"steps":
  [...], stat: [...]}}}, the gates' opening over training as each run logged it."""
  out = []
  for key, per_seed in _gate_files(runs, rows).items():
    curves = {}
    for seed, measured in sorted(per_seed.items()):
      training = measured.get("training", {})
      steps = sorted(training, key=int)
      if steps:
        curves[str(seed)] = {"steps": [int(t) for t in steps], **{
            stat: [training[t].get(stat, float("nan")) for t in steps] for stat in GATE_STATS}}
    if curves:
      out.append({"row": key, "label": runs_label(runs, key), "per_seed": curves})
  return out


def runs_label(runs: Sequence[runner.PlannedRun], key: str) -> str:
  return next(r.row.label for r in runs if r.row.key == key)


def _hardest(suite, runs, seeds, records, fraction) -> dict[str, Any]:
  reference = [r for r in runs if r.row.key == "reference"]
  main = next(t for t in suite.tables if t.key == "main")
  result = {"fraction": fraction, "reference": reference[0].name if reference else None,
            "rows": []}
  if not reference or (reference[0].row.key, reference[0].seed) not in records:
    return result
  chosen_by = records[(reference[0].row.key, reference[0].seed)]
  # At least 2 scenarios: a standard error needs them (a small evaluation split).
  ids = hardest_lib.hardest_scenarios(
      chosen_by, min(1.0, max(fraction, 2 / max(len(chosen_by.scenario_ids), 1))))
  planned = {r.row.key for r in runs}
  result["num_scenarios"] = len(ids)
  result["rows"] = [row_summary(suite.row(k), main.baseline_of(k), seeds, records, subset=ids)
                    for k in main.rows if k in planned]
  return result


# ---- Markdown ---------------------------------------------------------------------------------

def _cell(stats: Mapping | None, metric: str, digits: int = 3) -> str:
  if not stats:
    return "not run"
  mean, sd = stats["mean"][metric], stats["sd"][metric]
  if math.isnan(mean):
    return "-"
  return f"{mean:.{digits}f}" + ("" if math.isnan(sd) else f" ± {sd:.{digits}f}")


def _row_lines(entry: Mapping, metrics: Sequence[str], seeds: Sequence[int]) -> list[str]:
  label = entry["label"] + (f" (x = {entry['x']})" if entry.get("x") is not None else "")
  if entry["seeds"] and list(entry["seeds"]) != list(seeds):  # a fixed seed, or unfinished
    label += f" [seed{'s' if len(entry['seeds']) > 1 else ''} " + ", ".join(
        str(s) for s in entry["seeds"]) + "]"
  if not entry["seeds"]:
    return [f"| {label} | " + " | ".join("not run" for _ in metrics) + " |"]
  lines = [f"| {label} | " + " | ".join(_cell(entry["metrics"], m) for m in metrics) + " |",
           "| ± std. err. | " + " | ".join(f"±{entry['stderr']['mean'][m]:.3f}"
                                           for m in metrics) + " |"]
  if not entry["is_baseline"]:
    d, leads, paired = entry["delta_percent"], entry["lead"], entry["paired_stderr"]
    lines.append(f"| Δ vs {entry['baseline']} | " + " | ".join(
        f"{d['mean'][m]:+.2f}%" + ("" if math.isnan(d["sd"][m]) else f" ± {d['sd'][m]:.2f}")
        for m in metrics) + " |")
    lines.append("| lead (paired se) | " + " | ".join(
        f"{leads['mean'][m]:+.3f} ({paired['mean'][m]:.3f})" for m in metrics) + " |")
  return lines


def table_markdown(title: str, entries: Sequence[Mapping], seeds: Sequence[int],
                   note: str = "", metrics: Sequence[str] = METRICS) -> str:
  """One table; a row finished at other seeds than `seeds` names its own."""
  arrows = {m: "↓" if tables.LOWER_IS_BETTER[m] else "↑" for m in metrics}
  out = [f"### {title}", ""] + ([note, ""] if note else []) + [
      "| Method | " + " | ".join(f"{tables.LABELS[m]} ({arrows[m]})" for m in metrics) + " |",
      "|---|" + "---|" * len(metrics)]
  for entry in entries:
    out += _row_lines(entry, metrics, seeds)
  return "\n".join(out) + "\n"


def to_markdown(results: Mapping[str, Any], dataset: str, split: str,
                figures: Mapping[str, str]) -> str:
  """paper_tables.md: every table, then the figures (`figures`: {table key: file name})."""
  seeds = ", ".join(str(s) for s in results["seeds"])
  parts = [f"Data: {dataset}; the {split} split. Each value is the mean over the seeds "
           f"({seeds}) ± their standard deviation (none for one seed); \"± std. err.\": each "
           "run's jackknife standard error over scenarios, averaged over the seeds; \"Δ\": the "
           "relative change against the row named (mean ± sd over the seeds); \"lead\": how "
           "much better than that row, in the metric's units (> 0 better), with the paired "
           "standard error of the difference (same scenarios, same seed) averaged over the "
           "seeds. Each seed's value is in paper_results.json.\n"]
  for key, table in results["tables"].items():
    parts.append(table_markdown(table["title"], table["rows"], results["seeds"]))
    if key in figures:
      parts.append(f"![{table['title']}]({figures[key]})\n")
  hard = results["hardest"]
  if hard["rows"]:
    parts.append(table_markdown(
        f"Hardest {hard['fraction'] * 100:g}% of scenarios ({hard['num_scenarios']}), by the "
        f"minADE of {hard['reference']}", hard["rows"], results["seeds"],
        "Selected on the reference run, a baseline of its own seed that is neither of the "
        "runs compared, so the selection favours neither."))
  if "ablations" in figures:
    parts.append(f"![The ablations' leads]({figures['ablations']})\n")
  if results.get("gates"):
    parts.append(gates_markdown(results["gates"], results["seeds"]))
  if "gates" in figures:
    parts.append("Over training, as each run logged it (the training batches' answered agents "
                 "and scenes; each seed a thin line, their mean a thick one):\n")
    parts.append(f"![How far the gates open over training]({figures['gates']})\n")
  if results["missing"]:
    parts.append("Runs not finished (left out above): " + ", ".join(results["missing"]) + "\n")
  return "\n".join(parts)


def gates_markdown(entries: Sequence[Mapping], seeds: Sequence[int]) -> str:
  """The gates' opening table: per gain row and kept checkpoint, alpha and |alpha z|."""
  out = ["### How far the gates open", "",
         "On the validation split, at each kept checkpoint: the mean |α| over the answered "
         "agents and scenes (each counted per target), and the mean norm of the offset α·z it adds to the "
         "features (mean ± sd over the seeds). At step 0 a learned or constant gate is "
         "closed (α = config.model.pnf.initial_gain, 0 by default); with gain none α is 1 "
         "throughout, so its offset is the embedding's own norm.", "",
         "| Method | step | agent \\|α\\| | agent ‖α·z‖ | scene \\|α\\| | scene ‖α·z‖ |",
         "|---|---|---|---|---|---|"]
  for e in entries:
    label = e["label"] + ("" if e["seeds"] == list(seeds) else
                          " [seeds " + ", ".join(str(s) for s in e["seeds"]) + "]")
    out.append(f"| {label} | {e['step']} | " + " | ".join(
        _cell({"mean": {k: e[k]["mean"]}, "sd": {k: e[k]["sd"]}}, k) for k in GATE_STATS)
        + " |")
  return "\n".join(out) + "\n"


def to_json(results: Mapping[str, Any]) -> str:
  return tables.to_json(dict(results))


# ---- Files ------------------------------------------------------------------------------------

def _points(entries: Sequence[Mapping], metrics: Sequence[str]) -> list[dict]:
  """The figures' points of a table's non-baseline rows that have a finished seed."""
  points = []
  for e in entries:
    if e["is_baseline"] or not e["seeds"]:
      continue
    per_seed = {m: [e["per_seed"][str(s)]["lead"][m] for s in e["seeds"]] for m in metrics}
    points.append({"x": e.get("x"), "label": e["label"], "per_seed": per_seed,
                   "paired_stderr": {m: e["paired_stderr"]["mean"][m] for m in metrics}})
  return points


def figures(results: Mapping[str, Any], dataset: str) -> dict[str, Any]:
  """{table key or "ablations": matplotlib Figure}: each curve table's leads (latency,
  quality) and the gain and group ablations' leads as bars; only those with finished rows."""
  out = {}
  for key, table in results["tables"].items():
    points = _points(table["rows"], LEAD_METRICS)
    if table["kind"] == "curve" and points:
      out[key] = plots.lead_curve_figure(points, f"{table['title']} ({dataset})",
                                         table["x_label"])
  entries = {e["row"]: e for key in ("gain", "groups") if key in results["tables"]
             for e in results["tables"][key]["rows"]}  # a row in both tables drawn once
  bars = _points(list(entries.values()), LEAD_METRICS)
  if bars:
    out["ablations"] = plots.lead_bars_figure(
        bars, f"The gain and reasoning-group ablations ({dataset})")
  if results.get("gate_curves"):
    out["gates"] = plots.gate_curve_figure(
        results["gate_curves"], f"How far the PnF gates open over training ({dataset})")
  return out


def read(path: str) -> dict[str, Any]:
  """paper_results.json back as `build` made it (null back to NaN)."""
  def restore(x):
    if isinstance(x, dict):
      return {k: restore(v) for k, v in x.items()}
    if isinstance(x, list):
      return [restore(v) for v in x]
    return float("nan") if x is None else x
  return restore(json.loads(run_files.read(path)))


def write(results: Mapping[str, Any], workdir: str, dataset: str, split: str) -> dict[str, str]:
  """Writes DIR/paper_tables.md, DIR/paper_results.json and the figures (DIR/figures/*.png);
  returns {what: path}."""
  saved = {}
  for key, fig in figures(results, dataset).items():
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    run_files.write(os.path.join(workdir, "figures", f"{key}.png"), buffer.getvalue())
    saved[key] = f"figures/{key}.png"
  paths = {"markdown": run_files.write(os.path.join(workdir, "paper_tables.md"),
                                       to_markdown(results, dataset, split, saved)),
           "json": run_files.write(os.path.join(workdir, "paper_results.json"),
                                   to_json(results))}
  paths.update({f"figure_{k}": os.path.join(workdir, v) for k, v in saved.items()})
  return paths
