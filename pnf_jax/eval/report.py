"""Evaluation report of several runs: headline table with standard errors, per-type and
per-horizon breakdowns, and the hardest-split analysis, as Markdown and JSON.

  python -m pnf_jax.eval.report --run wayformer=base.npz --run pnf=pnf.npz \
      --baseline wayformer --dataset "synthetic WOMD-format data" --out reports/womd

writes reports/womd.md and .json (the tables) and reports/womd.png (`write_comparison_plot`:
per type and horizon, standard-error bars).

Each .npz is a `MotionMetricsAccumulator.save` of one run on the same scenarios: runs scored
on different scenario sets are refused (a comparison of them would mix scenario difficulty into
the deltas), unless `--intersect` restricts every run to the scenarios all of them have, which
the tables then say. Run names must be unique.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from pnf_jax import cli
from pnf_jax.eval import hardest, stderr, tables
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator
from pnf_jax.viz import plots


def same_scenarios(runs: dict[str, MotionMetricsAccumulator], baseline: str,
                   intersect: bool = False) -> tuple[dict[str, MotionMetricsAccumulator], str]:
  """The runs on one scenario set, and a note for the tables ("" when they already were).

  Raises ValueError naming each run that differs from `baseline`, unless `intersect`: then
  every run keeps the scenarios all runs have (in the baseline's order)."""
  if baseline not in runs:
    raise ValueError(f"--baseline {baseline!r} is not one of the runs {sorted(runs)}")
  for name, acc in runs.items():
    if len(acc.scenario_ids) < 2:
      raise ValueError(f"run {name!r} has {len(acc.scenario_ids)} scenario(s); standard "
                       "errors need at least 2")
  want = set(runs[baseline].scenario_ids)
  differ = {name: acc for name, acc in runs.items() if set(acc.scenario_ids) != want}
  if not differ:
    return runs, ""
  if not intersect:
    lines = [f"run {name!r}: {len(acc.scenario_ids)} scenarios, "
             f"{len(set(acc.scenario_ids) - want)} not in {baseline!r}, "
             f"{len(want - set(acc.scenario_ids))} of {baseline!r}'s missing"
             for name, acc in differ.items()]
    raise ValueError(f"the runs were scored on different scenarios ({'; '.join(lines)}; "
                     f"{baseline!r} has {len(want)}): pass --intersect to compare them on "
                     "the scenarios they share")
  common = set.intersection(*(set(acc.scenario_ids) for acc in runs.values()))
  ids = [s for s in runs[baseline].scenario_ids if s in common]
  if len(ids) < 2:
    raise ValueError(f"the runs share {len(ids)} scenario(s); a comparison needs at least 2")
  note = (f"the {len(ids)} scenarios all runs share (of "
          + ", ".join(f"{name} {len(acc.scenario_ids)}" for name, acc in runs.items()) + ")")
  return {name: acc.subset(ids) for name, acc in runs.items()}, note


def build_report(runs: dict[str, MotionMetricsAccumulator], baseline: str, dataset: str,
                 hardest_fraction: float = 0.1,
                 stderr_blocks: int = stderr.NUM_BLOCKS, intersect: bool = False) -> dict:
  """{"overall": comparison, "hardest": comparison, "hardest_scenarios": [...]}."""
  runs, note = same_scenarios(runs, baseline, intersect)
  if note:
    dataset = f"{dataset}; {note}"
  results = {name: acc.result() for name, acc in runs.items()}
  ses = {name: stderr.jackknife_standard_errors(acc, stderr_blocks)["leaderboard"]
         for name, acc in runs.items()}
  overall = tables.comparison(results, baseline, dataset, ses, title="Whole evaluation set")
  subset, hard = hardest.hardest_split_results(runs, baseline, hardest_fraction)
  pct = f"{hardest_fraction * 100:g}%"
  hardest_table = tables.comparison(
      hard, baseline, dataset,
      title=f"Hardest {pct} of scenarios by {baseline}'s minADE ({len(subset)} scenarios)")
  return {"overall": overall, "hardest": hardest_table, "hardest_scenarios": subset}


def report_markdown(report: dict) -> str:
  groups = ("leaderboard", "VEHICLE", "PEDESTRIAN", "CYCLIST", "3s", "5s", "8s")
  return (tables.to_markdown(report["overall"], groups) + "\n"
          + tables.to_markdown(report["hardest"], ("leaderboard",)))


def load_runs(parser: argparse.ArgumentParser, specs: list[str], load, what: str) -> dict:
  """{name: load(path)} of `--run NAME=PATH` flags; a parser error for a malformed flag, a
  name given twice or a file `load` refuses (it is not `what`)."""
  runs = {}
  for spec in specs:
    name, sep, path = spec.partition("=")
    if not sep:
      parser.error(f"--run expects NAME=PATH, got {spec!r}")
    if name in runs:
      parser.error(f"--run {name!r} is given twice: run names must be unique")
    try:
      runs[name] = load(path)
    except (OSError, KeyError, ValueError) as e:
      parser.error(f"--run {name}={path}: not {what} ({e})")
  return runs


def write_comparison_plot(path: str, runs: dict[str, MotionMetricsAccumulator], title: str,
                          num_blocks: int = stderr.NUM_BLOCKS) -> str:
  """The runs' chart (`viz.plots`): every type x horizon breakdown, jackknife error bars."""
  keys = tuple(k for k, _ in plots.breakdowns())
  return plots.write_comparison(
      path, {n: acc.result() for n, acc in runs.items()},
      {n: stderr.jackknife_standard_errors(acc, num_blocks, breakdowns=keys)
       for n, acc in runs.items()}, title)


@cli.user_errors_as_one_line("pnf_jax.eval.report")
def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--run", action="append", required=True, metavar="NAME=PATH.npz")
  parser.add_argument("--baseline", required=True)
  parser.add_argument("--dataset", required=True,
                      help="what the runs were evaluated on; printed with every table")
  parser.add_argument("--out", required=True, help="output path prefix (.md and .json)")
  parser.add_argument("--hardest-fraction", type=float, default=0.1)
  parser.add_argument("--stderr-blocks", type=int, default=stderr.NUM_BLOCKS,
                      help="jackknife blocks for mAP/SoftmAP (the means use delete-one)")
  parser.add_argument("--intersect", action="store_true",
                      help="compare runs of different scenario sets on the ones they share")
  args = parser.parse_args(argv)
  runs = load_runs(parser, args.run, MotionMetricsAccumulator.load, "a metric-records file")
  report = build_report(runs, args.baseline, args.dataset, args.hardest_fraction,
                        args.stderr_blocks, args.intersect)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  plot = out.with_suffix(".png")
  out.with_suffix(".md").write_text(
      f"{report_markdown(report)}\n![Per type and horizon, standard-error bars]({plot.name})\n")
  tables_json = {"overall": report["overall"], "hardest": report["hardest"],
                 "hardest_scenarios": report["hardest_scenarios"]}
  out.with_suffix(".json").write_text(json.dumps(
      json.loads(tables.to_json(tables_json)), indent=2))
  compared, _ = same_scenarios(runs, args.baseline, args.intersect)
  write_comparison_plot(str(plot), compared, args.dataset, args.stderr_blocks)
  print(report_markdown(report))


if __name__ == "__main__":
  main()
