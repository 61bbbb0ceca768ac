"""The one-command demo: synthetic WOMD data -> simulated MLLM answers -> baseline vs +PnF.

`python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=DIR` with no
`config.data.train_files` runs `run_demo` on the config's `demo` variant (its data, model and
run sizes; `config.demo` says what to generate and how to schedule the two runs):
  1. generates a synthetic WOMD-format dataset once (cached under `config.demo.data_dir`, by
     default $PNF_JAX_CACHE or ~/.cache/pnf_jax, keyed by the generator settings);
  2. annotates it with the simulated MLLM backend through the real prompt/parse/sidecar path
     (`pnf_jax.mllm.annotate`; cached answers make a re-run free); side by side (3.), this
     runs in the +PnF run's process while the baseline already starts;
  3. trains a baseline and a +PnF model of the config's sizes with the same data, seed and
     steps (`train.train_and_evaluate` into DIR/baseline and DIR/pnf, resumable); on
     a CPU-only host with two or more cores and `config.demo.side_by_side_min_available_gb`
     of available memory the two runs train side by side, each in its own process
     (`pnf_jax.train.processes`; `config.demo.side_by_side=False` runs them in turn);
  4. evaluates both on the validation split during training (every choice of the demo's
     settings is made on it) and once, at the end, on the test split (the headline, on which
     nothing is chosen); prints the comparison table (labelled SYNTHETIC, and ORACLE when the
     simulated MLLM reads the future) and writes DIR/demo_report.json:
       {"split": "test", "baseline": {"minADE": .., "minADE_stderr": .., ..., "SoftmAP_stderr":
        ..}, "pnf": {...}, "synthetic": true, "comparison": {...}, "by_type": {"VEHICLE":
        {"minADE": {"baseline", "pnf", "improvement", "paired_stderr"}, ..}, ..},
        "validation": {the same blocks on the validation split}, "meta": {...}}
     and DIR/demo_report.md (test split, per type and horizon, `pnf_jax.eval.tables` format),
     with DIR/demo_comparison.png (the same per type and horizon, standard-error bars) and
     the pictures of the `config.demo.pictures` test scenes where +PnF's minADE fell most and
     rose most, baseline and +PnF side by side (DIR/viz/test_compared/).
The two runs' configs are the given one with PnF off and on (`run_config`), so every option
of the config carries over: `--config=configs/womd_wayformer.py:gain=constant` demos that
ablation.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import resource
import time
from typing import Any, NamedTuple, Sequence

import ml_collections

from pnf_jax.train import host_memory
from pnf_jax.train import logs
from pnf_jax.train import processes
from pnf_jax.train import sidecars as sidecars_lib
from pnf_jax.data import paths
from pnf_jax.data.synthetic import config as synthetic_config_lib
from pnf_jax.data.synthetic import writer as synthetic_writer
from pnf_jax.eval import report as report_lib
from pnf_jax.eval import stderr, tables
from pnf_jax.metrics import womd

SYNTHETIC_LABEL = ("SYNTHETIC DATA: generated WOMD-format scenes with SIMULATED MLLM answers; "
                   "these numbers are not WOMD results")
REPORT_METRICS = ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP")
LOWER_IS_BETTER = {"minADE": True, "minFDE": True, "MissRate": True, "mAP": False,
                   "SoftmAP": False}
RUNS = (("baseline", False), ("pnf", True))
ORACLE_LABEL = ("ORACLE: the simulated MLLM's intentions are read from the simulated future "
                "(mllm.simulated.knowledge=future_oracle), a foresight no real MLLM has")


class Splits(NamedTuple):
  """The globs of the demo dataset's splits."""
  train: str
  validation: str
  test: str


def label(config: ml_collections.ConfigDict) -> str:
  """What every printed demo result says it is."""
  if config.mllm.backend == "simulated" and config.mllm.simulated.knowledge == "future_oracle":
    return f"{SYNTHETIC_LABEL}. {ORACLE_LABEL}"
  return SYNTHETIC_LABEL

# The report's per-type view: the leaderboard averages these types with equal weight, so a
# type with few targets (the demo's cyclists) moves it as much as the vehicles, whose answers
# carry most of the information.
TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
BY_TYPE_METRICS = ("minADE", "minFDE", "mAP")


def _improvement(metric: str, baseline: float, pnf: float) -> float:
  """+PnF's lead on `metric`: > 0 when +PnF is better."""
  return baseline - pnf if LOWER_IS_BETTER[metric] else pnf - baseline


def _cache_root() -> str:
  return paths.cache_dir()


def dataset_dir(config: ml_collections.ConfigDict) -> str:
  """Where the demo's synthetic dataset lives: demo.data_dir, else a folder keyed by settings."""
  if config.demo.data_dir:
    return config.demo.data_dir
  key = json.dumps({"generator": synthetic_config_lib.GENERATOR_VERSION,
                    "synthetic": config.demo.synthetic.to_dict(),
                    "train": config.demo.num_train_scenarios,
                    "validation": config.demo.num_validation_scenarios,
                    "test": config.demo.num_test_scenarios,
                    "seed": config.demo.seed}, sort_keys=True, default=str)
  digest = hashlib.sha256(key.encode()).hexdigest()[:12]
  return os.path.join(_cache_root(), "synthetic_womd", digest)


def ensure_dataset(config: ml_collections.ConfigDict) -> Splits:
  """Generates the synthetic train/validation/test shards unless cached; returns their globs.

  The three splits are disjoint scenes of one seed. The writer keeps finished shards, so a
  killed generation continues; `COMPLETE` marks a finished dataset (then nothing is read or
  generated).
  """
  directory = dataset_dir(config)
  d = config.demo
  counts = (("train", d.num_train_scenarios), ("validation", d.num_validation_scenarios),
            ("testing", d.num_test_scenarios))  # WOMD's name of its test split
  if not os.path.exists(os.path.join(directory, "COMPLETE")):
    t0 = time.perf_counter()
    workers = d.num_workers or (1 if d.num_train_scenarios < 200 else min(os.cpu_count() or 1, 8))
    splits = [(split, count, max(1, min(d.num_shards, count))) for split, count in counts]
    print(f"[demo] generating {d.num_train_scenarios} synthetic train, "
          f"{d.num_validation_scenarios} validation and {d.num_test_scenarios} test scenarios "
          f"into {directory}", flush=True)
    synthetic_writer.write_splits(directory, splits, d.seed, d.synthetic,
                                  num_workers=workers)
    with open(os.path.join(directory, "COMPLETE"), "w") as f:
      f.write(f"generated in {time.perf_counter() - t0:.1f} s\n")
  return Splits(*(os.path.join(directory, f"{split}.tfrecord-*") for split, _ in counts))


def run_config(config: ml_collections.ConfigDict, train_glob: str, eval_glob: str,
               sidecar_dir: str, pnf: bool, test_glob: str = "") -> ml_collections.ConfigDict:
  """The config of one demo run: the given config on the generated data, PnF on or off."""
  c = ml_collections.ConfigDict(config.to_dict())
  c.data.train_files, c.data.eval_files = train_glob, eval_glob
  c.data.test_files = test_glob
  # The generated records hold the generator's sample count, whatever the overrides said.
  c.data.num_roadgraph_samples = config.demo.synthetic.num_roadgraph_samples
  c.data.sidecar_dir = sidecar_dir if pnf else ""
  c.model.pnf.enabled = pnf
  # Both runs fit the same intention points (same files and seed): fitted once, kept with the
  # dataset.
  if "decoder" in c.model:  # Wayformer's (MotionLM has no intention points)
    c.model.decoder.intention_points_cache_dir = (
        config.model.decoder.intention_points_cache_dir or os.path.dirname(train_glob))
  if config.demo.compilation_cache and not c.train.compilation_cache_dir:
    c.train.compilation_cache_dir = os.path.join(_cache_root(), "jax_compilation")
  return c


def run_demo(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Runs the whole demo (see the module docstring) and returns the report dict."""
  with host_memory.TreeMemoryPeak() as memory:
    report = _run_demo(config, workdir)
  # Sampled every 0.5 s over this process and its children (the side-by-side runs, the data
  # generators): RSS counts shared library pages once per process, PSS once in all.
  report["meta"]["peak_tree_rss_mb"] = memory.rss_mb
  report["meta"]["peak_tree_pss_mb"] = memory.pss_mb
  path = os.path.join(workdir, "demo_report.json")
  with open(path, "w") as f:
    json.dump(report, f, indent=1, sort_keys=True)
  print(format_table(report), flush=True)
  memory_note = ""
  if memory.rss_mb is not None:
    memory_note = (f", peak memory {memory.pss_mb:,.0f} MB (PSS; RSS summed over the "
                   f"processes {memory.rss_mb:,.0f} MB)")
  print(f"[demo] report: {path} (+ demo_report.md), "
        f"{report['meta']['seconds']['total']:.0f} s{memory_note}", flush=True)
  return report


def prepare_dataset(config_dict: dict) -> tuple[Splits, float]:
  """`ensure_dataset`: (splits, seconds). Takes the config as a dict so that it can run in a
  child process."""
  t0 = time.perf_counter()
  splits = ensure_dataset(ml_collections.ConfigDict(config_dict))
  return Splits(*splits), time.perf_counter() - t0


def prepare_sidecars(config_dict: dict, globs: Sequence[str]) -> None:
  """`ensure_sidecars` from the config as a dict: the +PnF run's `prepare` work."""
  sidecars_lib.ensure_sidecars(ml_collections.ConfigDict(config_dict), globs)


def _run_demo(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  t0 = time.perf_counter()
  os.makedirs(workdir, exist_ok=True)
  print(label(config), flush=True)
  side_by_side = config.demo.side_by_side and processes.side_by_side_possible(
      len(RUNS), config.demo.side_by_side_min_available_gb)
  if side_by_side:
    # In a child: then this process, which waits while the runs train, never loads the
    # generator's libraries (its RSS would count once more in the side-by-side peak).
    (splits, data_s), _ = processes.call_in_child("data", prepare_dataset, config.to_dict())
  else:
    splits, data_s = prepare_dataset(config.to_dict())
  splits = Splits(*splits)
  t_data = time.perf_counter()
  sidecars = sidecars_lib.sidecar_dir(config, splits.train)
  # The +PnF run's MLLM annotation is its `prepare` work: side by side, in its own process
  # while the baseline already starts (that process loads TensorFlow to train anyway).
  annotate = functools.partial(prepare_sidecars, config.to_dict(), list(splits))
  runs = [processes.RunSpec(name, run_config(config, splits.train, splits.validation, sidecars,
                                             pnf, test_glob=splits.test),
                            os.path.join(workdir, name), annotate if pnf else None)
          for name, pnf in RUNS]
  for (name, pnf), spec in zip(RUNS, runs):
    print(f"[demo] training {name} "
          f"({f'+PnF, gain {config.model.pnf.gain}' if pnf else 'no MLLM features'}) in "
          f"{spec.workdir}{', side by side' if side_by_side else ''}", flush=True)
  if side_by_side:
    host_memory.release_free_memory()  # this process waits while the runs train
    results = processes.train_side_by_side(runs)
    metrics = {name: r.metrics for name, r in results.items()}
    child_rss_mb = sum(r.peak_rss_mb for r in results.values())
    mllm_s = sum(r.prepare_s for r in results.values())
  if not side_by_side:
    # The training code (and TensorFlow with it) loads in this process only to train in turn.
    from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
    metrics, child_rss_mb, mllm_s = {}, 0.0, 0.0
    for spec in runs:
      mllm_s += processes.run_prepare(spec.prepare)
      metrics[spec.name] = train.train_and_evaluate(spec.config, spec.workdir,
                                                    progress_label=spec.name)
  def load(tag):
    return {spec.name: womd.MotionMetricsAccumulator.load(
        logs.records_path(spec.workdir, tag, config.train.num_steps)) for spec in runs}
  accumulators, validation = load("test"), load("eval")
  # The headline is the test split's; the validation figures, on which settings are chosen,
  # go beside them.
  report = {"split": "test", **build_report(accumulators),
            "validation": {"split": "validation", **build_report(validation)}}
  report["meta"] = {
      "label": label(config), "data": os.path.dirname(splits.train), "sidecars": sidecars,
      "mllm_backend": config.mllm.backend,
      "mllm_knowledge": (config.mllm.simulated.knowledge if config.mllm.backend == "simulated"
                         else "real"),
      "pnf_gain": config.model.pnf.gain,
      "num_test_scenarios": len(accumulators["pnf"].scenario_ids),
      "num_validation_scenarios": len(validation["pnf"].scenario_ids),
      "num_train_scenarios": config.demo.num_train_scenarios,
      "train_steps": config.train.num_steps,
      "side_by_side": side_by_side,
      # Side by side, "mllm" is spent in the +PnF run's process, within "train_and_eval".
      "seconds": {"data": data_s, "mllm": mllm_s,
                  "train_and_eval": time.perf_counter() - t_data,
                  "total": time.perf_counter() - t0},
      # Side by side: this process's peak plus each child's (a bound on their sum at any time).
      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 + child_rss_mb}
  # The full breakdown (per type and horizon) in the project's comparison-table format.
  table = tables.comparison({n: a.result() for n, a in accumulators.items()}, "baseline",
                            label(config), stderrs={n: {k: report[n][f"{k}_stderr"]
                                                        for k in REPORT_METRICS}
                                                    for n, _ in RUNS},
                            title="Demo: baseline vs +PnF, test split")
  report_lib.write_comparison_plot(os.path.join(workdir, "demo_comparison.png"), accumulators,
                                   label(config))
  scenes = []
  if config.demo.pictures:
    # Restoring the runs loads TensorFlow: side by side, in a child, as the data preparation.
    args = ({spec.name: spec.workdir for spec in runs}, splits.test, workdir,
            config.demo.pictures)
    scenes = (processes.call_in_child("pictures", draw_demo_scenes, *args)[0] if side_by_side
              else draw_demo_scenes(*args))
  report["scenes"] = [{"scenario_id": s, "minADE_change": d, "picture": p} for s, d, p in scenes]
  with open(os.path.join(workdir, "demo_report.md"), "w") as f:
    f.write(tables.to_markdown(table, ("leaderboard", "VEHICLE", "PEDESTRIAN", "CYCLIST",
                                       "3s", "5s", "8s")))
    f.write("\n![Per type and horizon, standard-error bars](demo_comparison.png)\n")
    f.write(_scenes_markdown(scenes, workdir))
  return report


def draw_demo_scenes(workdirs: dict[str, str], test_glob: str, workdir: str,
                     count: int) -> list[tuple[str, float, str]]:
  """Draws the `count` test scenes where +PnF's minADE fell most and the `count` where it
  rose most, baseline and +PnF side by side, into workdir/viz/test_compared/; returns
  (scenario id, minADE change, picture path) of each, gains first."""
  from pnf_jax.train import scene_compare  # pylint: disable=g-import-not-at-top
  chosen = scene_compare.most_changed(workdirs["baseline"], workdirs["pnf"], "test", count)
  paths = scene_compare.render_runs(
      {"baseline": workdirs["baseline"], "+PnF": workdirs["pnf"]}, [s for s, _ in chosen],
      os.path.join(workdir, "viz", "test_compared"), files=test_glob, checkpoint="latest")
  return [(s, float(d), p) for (s, d), p in zip(chosen, paths)]


def _scenes_markdown(scenes: Sequence[tuple[str, float, str]], workdir: str) -> str:
  if not scenes:
    return ""
  lines = ["", "## Scenes where +PnF gained and lost most (test split, the scenario's minADE)",
           "", "| scenario | minADE change (m) | picture |", "|---|---|---|"]
  images = [""]
  for scenario_id, change, path in scenes:
    rel = os.path.relpath(path, workdir)
    lines.append(f"| {scenario_id} | {change:+.3f} ({'gained' if change < 0 else 'lost'}) | "
                 f"[{os.path.basename(rel)}]({rel}) |")
    images.append(f"![{scenario_id}]({rel})")
  lines += images
  return "\n".join(lines) + "\n"


def build_report(accumulators: dict[str, womd.MotionMetricsAccumulator]) -> dict[str, Any]:
  """The report's runs (leaderboard averages + jackknife standard errors over scenarios, as
  the training loop logs them) and their comparison, from the runs' metric records."""
  report: dict[str, Any] = {"synthetic": True}
  for name, _ in RUNS:
    leaderboard = accumulators[name].result()["leaderboard"]
    errors = stderr.jackknife_standard_errors(accumulators[name])["leaderboard"]
    report[name] = {}
    for k in REPORT_METRICS:
      report[name][k] = float(leaderboard[k])
      report[name][f"{k}_stderr"] = float(errors[k])
  paired = stderr.paired_difference_stderrs(accumulators["baseline"], accumulators["pnf"],
                                            REPORT_METRICS, ("leaderboard",) + TYPES)
  comparison = {}
  for k in REPORT_METRICS:
    delta = report["pnf"][k] - report["baseline"][k]
    gain = _improvement(k, report["baseline"][k], report["pnf"][k])
    run_se = max(report["baseline"][f"{k}_stderr"], report["pnf"][f"{k}_stderr"])
    se = paired["leaderboard"][k]
    comparison[k] = {"delta": delta, "improvement": gain, "max_run_stderr": run_se,
                     "paired_stderr": se,
                     "pnf_ahead_by_more_than_stderr": bool(gain > run_se),
                     "pnf_ahead_by_more_than_paired_stderr": bool(gain > se)}
  results = {name: acc.result() for name, acc in accumulators.items()}
  by_type = {}
  for t in TYPES:
    by_type[t] = {}
    for k in BY_TYPE_METRICS:
      b, p = (float(stderr.breakdown_value(results[n], t, k)) for n, _ in RUNS)
      by_type[t][k] = {"baseline": b, "pnf": p, "improvement": _improvement(k, b, p),
                       "paired_stderr": paired[t][k]}
  report["by_type"] = by_type
  report["comparison"] = comparison
  return report


def format_table(report: dict[str, Any]) -> str:
  """The comparison table of the test split, labelled SYNTHETIC (and ORACLE where it is),
  with the validation split's improvements beside it."""
  label_text = report.get("meta", {}).get("label", SYNTHETIC_LABEL)
  lines = ["", f"=== {label_text} ===",
           f"{report.get('split', 'eval')} split:",
           f"{'metric':<9}{'baseline':>18}{'+PnF':>18}{'improvement':>13}{'paired se':>11}"
           "  ahead by > run se / paired se"]
  for k in REPORT_METRICS:
    b, p, c = report["baseline"], report["pnf"], report["comparison"][k]
    lines.append(f"{k:<9}{b[k]:>9.4f} ± {b[k + '_stderr']:<6.4f}{p[k]:>9.4f} ± "
                 f"{p[k + '_stderr']:<6.4f}{c['improvement']:>+13.4f}{c['paired_stderr']:>11.4f}"
                 f"  {'yes' if c['pnf_ahead_by_more_than_stderr'] else 'no'} / "
                 f"{'yes' if c['pnf_ahead_by_more_than_paired_stderr'] else 'no'}")
  lines.append("(improvement > 0: +PnF better; ± is each run's jackknife standard error over "
               "scenarios; paired se: of the difference on the same scenarios)")
  lines.append("per type (the leaderboard averages them), +PnF improvement (paired se):")
  for t in TYPES:
    lines.append(f"  {t:<11}" + "  ".join(f"{k} {c['improvement']:+.4f} ({c['paired_stderr']:.4f})"
                                           for k, c in report["by_type"][t].items()))
  if "validation" in report:
    v = report["validation"]["comparison"]
    lines.append("validation split (where settings are chosen), +PnF improvement (paired se): "
                 + "  ".join(f"{k} {v[k]['improvement']:+.4f} ({v[k]['paired_stderr']:.4f})"
                             for k in REPORT_METRICS))
  return "\n".join(lines)
