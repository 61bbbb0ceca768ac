"""Evaluation report of several runs: headline table with standard errors, per-type and
per-horizon breakdowns, and the hardest-split analysis, as Markdown and JSON.

  python -m pnf_jax.eval.report --run wayformer=base.npz --run pnf=pnf.npz \
      --baseline wayformer --dataset "synthetic WOMD-format data" --out reports/womd

Each .npz is a `MotionMetricsAccumulator.save` of one run on the same scenarios.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from pnf_jax.eval import hardest, stderr, tables
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator


def build_report(runs: dict[str, MotionMetricsAccumulator], baseline: str, dataset: str,
                 hardest_fraction: float = 0.1,
                 stderr_blocks: int = stderr.NUM_BLOCKS) -> dict:
  """{"overall": comparison, "hardest": comparison, "hardest_scenarios": [...]}."""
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
  args = parser.parse_args(argv)
  runs = {}
  for spec in args.run:
    name, sep, path = spec.partition("=")
    if not sep:
      parser.error(f"--run expects NAME=PATH, got {spec!r}")
    runs[name] = MotionMetricsAccumulator.load(path)
  report = build_report(runs, args.baseline, args.dataset, args.hardest_fraction,
                        args.stderr_blocks)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  out.with_suffix(".md").write_text(report_markdown(report))
  tables_json = {"overall": report["overall"], "hardest": report["hardest"],
                 "hardest_scenarios": report["hardest_scenarios"]}
  out.with_suffix(".json").write_text(json.dumps(
      json.loads(tables.to_json(tables_json)), indent=2))
  print(report_markdown(report))


if __name__ == "__main__":
  main()
