"""Plans and runs a suite: one training run per (row, seed), each in its own folder.

  DIR/runs/<row key>/seed_<s>/   a `pnf_jax.main` workdir (config.json, checkpoints, eval/)

A run whose final records exist is finished and skipped; any other resumes from its latest
checkpoint (the training loop's own resume), so a killed suite is continued by running the same
command again. Runs go one after another, each in a fresh child process, or `parallel` at a time
(the demo's side-by-side rule: on a CPU-only host a small step uses about one core).

With no `config.data.train_files`, every row trains on the synthetic demo's dataset and its
simulated MLLM answers (one sidecar folder per MLLM setting, annotated before any run starts).
On real data the PnF rows read `sidecar_root/k<delay>` (answers made with
`tools/annotate.py --mllm.time_offset_s=<delay>`), and the rows that only the simulated MLLM can
make (its accuracy, the ORACLE) are left out.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Callable, Mapping, Sequence

import ml_collections
from ml_collections.config_flags import config_path

from pnf_jax import config_args
from pnf_jax.data.tfds import reader as tfds_reader
from pnf_jax.experiments import suites
from pnf_jax.train import demo
from pnf_jax.train import logs
from pnf_jax.train import processes
from pnf_jax.train import run_files
from pnf_jax.train import sidecars as sidecars_lib

# The variants a suite sets itself: the experiment's config may not fix them.
SUITE_VARIANTS = ("baseline", "gain", "groups", "delay") + tuple(
    f"no_{g}" for g in ("signal", "intention", "type", "scene"))


@dataclasses.dataclass(frozen=True)
class Experiment:
  """What the suite runs on: the config file and its command line.

  config_file: the experiment's config file (Wayformer's); the MotionLM rows use the file
    of the same name with "motionlm" for "wayformer" beside it.
  variant: the file's variant tokens (e.g. "preset=paper"; the demo's "demo" is added when no
    data is configured).
  overrides: {config path: value} of the command line (`--config.train.num_steps=...`).
  sidecar_root: real data: the folder of the PnF rows' sidecars, `k0`, `k1`, `k2` in it.
  """
  config_file: str
  variant: str = ""
  overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  sidecar_root: str = ""


@dataclasses.dataclass(frozen=True)
class PlannedRun:
  row: suites.Row
  seed: int
  config: ml_collections.ConfigDict
  workdir: str

  @property
  def name(self) -> str:
    return f"{self.row.key}/seed_{self.seed}"


def records_tag(config: ml_collections.ConfigDict) -> str:
  """The split the tables read: the test split where the runs have one, else validation."""
  return "test" if config.data.test_files else "eval"


def finished(run: PlannedRun) -> bool:
  """Whether the run's final records (of `records_tag`) exist."""
  return run_files.exists(logs.records_file(run.workdir, records_tag(run.config),
                                            run.config.train.num_steps))


def latest_checkpoint(run: PlannedRun) -> int | None:
  """The step of the run's latest checkpoint (orbax step folders), or None."""
  directory = os.path.join(run.workdir, "checkpoints")
  if not os.path.isdir(directory):
    return None
  steps = [int(n) for n in os.listdir(directory) if n.isdigit()]
  return max(steps) if steps else None


def model_config_file(experiment: Experiment, model: str) -> str:
  if model == "wayformer":
    return experiment.config_file
  folder, name = os.path.split(experiment.config_file)
  if "wayformer" not in name:
    raise ValueError(f"{experiment.config_file}: the MotionLM rows need the file's MotionLM "
                     "sibling (a name with wayformer in it); pass --models=wayformer")
  return os.path.join(folder, name.replace("wayformer", "motionlm"))


def row_config(experiment: Experiment, row: suites.Row, seed: int, smoke: bool
               ) -> ml_collections.ConfigDict:
  """The config of one row at one seed, before its data are pointed at (`plan`): the file's
  `demo` variant where no training data is configured, as `pnf_jax.main` runs it."""
  tokens = [t.strip() for t in experiment.variant.split(",") if t.strip()]
  fixed = [t for t in tokens if t.partition("=")[0] in SUITE_VARIANTS]
  if fixed:
    raise ValueError(f"the config variant {','.join(fixed)} is set by the suite's rows; "
                     "leave it out of --config")
  tokens += (["tiny"] if smoke and "tiny" not in tokens else [])
  tokens += [t for t in row.variant.split(",") if t]
  module = config_args.load_config_file(model_config_file(experiment, row.model))

  def build(extra):
    config = module.get_config(",".join(tokens + extra))
    if smoke:  # `tiny`'s steps (and programs), evaluated once, no pictures
      config.train.eval_every_steps = config.checkpoint.every_steps = config.train.num_steps
      config.logging.eval_pictures = 0
    for key, value in experiment.overrides.items():
      config_path.set_value(key, config, value)
    for key, value in row.overrides:
      config_path.set_value(key, config, value)
    config.train.seed = config.data.seed = seed
    return config

  config = build([])
  if config.data.get("dataset") == "nuscenes":
    raise ValueError("the suites run on WOMD-format data (the synthetic demo's or WOMD); for "
                     "nuScenes train the rows with pnf_jax.main and compare them with "
                     "pnf_jax.eval.nuscenes_report")
  return config if uses_real_data(config) or "demo" in tokens else build(["demo"])


def uses_real_data(config: ml_collections.ConfigDict) -> bool:
  return bool(config.data.train_files)


def plan(experiment: Experiment, suite: suites.Suite, seeds: Sequence[int], workdir: str,
         smoke: bool = False) -> tuple[list[PlannedRun], list[str]]:
  """(the runs of every row and seed, seed by seed; notes on rows left out).

  On the demo's data the runs' data and sidecar folders are set here (the dataset is
  generated if it is not cached); the sidecars themselves are made by `prepare_sidecars`.
  """
  runs, notes = [], []
  splits = None
  # Seed by seed, the fixed-seed rows after the first: a suite stopped early has whole
  # tables of its first seeds.
  fixed = [(row, row.seed) for row in suite.rows if row.seed is not None]
  order = []
  for i, seed in enumerate(seeds):
    order += [(row, seed) for row in suite.rows if row.seed is None] + (fixed if i == 0 else [])
  for row, seed in order:
    config = row_config(experiment, row, seed, smoke)
    if not uses_real_data(config):
      if splits is None:
        splits = demo.ensure_dataset(config)
      sidecar_dir = sidecars_lib.sidecar_dir(config, splits.train) if row.pnf else ""
      config = demo.run_config(config, splits.train, splits.validation, sidecar_dir, row.pnf,
                               test_glob=splits.test)
    else:
      if tfds_reader.tfds_split_keys(config.data):
        raise ValueError("the suites read shards and one sidecar folder per MLLM setting "
                         "(--sidecar_root); a TFDS dataset holds one setting's answers, or "
                         "none: give the suite the shards")
      if row.simulated_only and config.mllm.backend != "simulated":
        if seed == seeds[0]:
          notes.append(f"{row.key}: left out (only the simulated MLLM can make it)")
        continue
      config.model.pnf.enabled = row.pnf
      config.data.sidecar_dir = _real_sidecars(experiment, config) if row.pnf else ""
    runs.append(PlannedRun(row, seed, config,
                           os.path.join(workdir, "runs", row.key, f"seed_{seed}")))
  return runs, notes


def _real_sidecars(experiment: Experiment, config: ml_collections.ConfigDict) -> str:
  delay = int(config.mllm.time_offset_s)
  if experiment.sidecar_root:
    directory = os.path.join(experiment.sidecar_root, f"k{delay}")
  elif delay == 0 and config.data.sidecar_dir:
    directory = config.data.sidecar_dir
  else:
    raise ValueError("the PnF rows on real data need --sidecar_root=DIR holding k0, k1, k2 "
                     "(tools/annotate.py --mllm.time_offset_s=K --sidecar_dir=DIR/kK)")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"{directory}: no sidecars for answers {delay} s old (make them "
                            f"with tools/annotate.py --mllm.time_offset_s={delay} "
                            f"--sidecar_dir={directory})")
  return directory


def prepare_sidecars(runs: Sequence[PlannedRun], in_process: bool = False) -> list[str]:
  """Annotates the demo data once per MLLM setting the PnF runs need (cached: a finished
  folder is not touched); returns the folders. In a child process unless `in_process`, so that
  this process never loads TensorFlow."""
  todo: dict[str, dict] = {}
  for run in runs:
    c = run.config
    if c.model.pnf.enabled and c.data.sidecar_dir and c.mllm.backend == "simulated":
      todo.setdefault(c.data.sidecar_dir, c.to_dict())
  data = runs[0].config.data if runs else None  # every run reads the same demo splits
  globs = [data.train_files, data.eval_files, data.test_files] if data else []
  for config_dict in todo.values():
    if in_process:
      demo.prepare_sidecars(config_dict, globs)
    else:
      processes.call_in_child("sidecars", demo.prepare_sidecars, config_dict, globs)
  return list(todo)


def run_all(runs: Sequence[PlannedRun], parallel: int,
            log: Callable[[str], None] = print) -> dict[str, str]:
  """Trains every unfinished run; returns {run name: why it failed} (empty: all finished).

  parallel >= 1: that many child processes at a time (a failed run does not stop the
  others); 0: in this process, one after another (notebooks, tests; a failure raises).
  """
  todo = [r for r in runs if not finished(r)]
  log(f"[experiments] {len(runs) - len(todo)} of {len(runs)} runs finished already; "
      f"{len(todo)} to train{f', {parallel} at a time' if parallel > 1 else ''}")
  if not todo:
    return {}
  t0 = time.perf_counter()
  done = []

  def report(name: str, result) -> None:
    done.append(name)
    log(f"[experiments] {len(done)}/{len(todo)} {name} "
        f"{'done' if result is not None else 'FAILED'} ({time.perf_counter() - t0:.0f} s)")

  if parallel == 0:
    from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
    for run in todo:
      train.train_and_evaluate(run.config, run.workdir, progress_label=run.name)
      report(run.name, True)
    return {}
  specs = [processes.RunSpec(r.name, r.config, r.workdir) for r in todo]
  _, failures = processes.train_in_pool(specs, parallel, keep_going=True, on_done=report)
  return failures


def measure_gates(runs: Sequence[PlannedRun], rows: Sequence[str], in_process: bool = False,
                  log: Callable[[str], None] = print) -> None:
  """Writes `eval/gate_opening.json` (`train.gate_opening`: the PnF gates' opening at every
  kept checkpoint) for the finished runs of `rows` that lack it; each in a child process unless
  `in_process`."""
  todo = [r for r in runs if r.row.key in rows and r.config.model.pnf.enabled and finished(r)
          and not run_files.exists(gate_opening_file(r))]
  for run in todo:
    if in_process:
      _gate_opening(run.config.to_dict(), run.workdir)
    else:
      processes.call_in_child("gates", _gate_opening, run.config.to_dict(), run.workdir)
    log(f"[experiments] gate opening measured: {run.name}")


def gate_opening_file(run: PlannedRun) -> str:
  return os.path.join(run.workdir, "eval", "gate_opening.json")


def _gate_opening(config_dict: dict, workdir: str) -> None:
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  train.gate_opening(ml_collections.ConfigDict(config_dict), workdir)


def time_train_step(config_dict: dict, steps: int = 3) -> float:
  """Seconds per train step of `config_dict`'s model on a random batch of its sizes (after
  compiling): the dry run's estimate. Run in a child (`processes.call_in_child`)."""
  # pylint: disable=g-import-not-at-top
  import jax
  from pnf_jax.data import batch as batch_lib
  from pnf_jax.train import parallel as parallel_lib
  from pnf_jax.train import train
  config = ml_collections.ConfigDict(config_dict)
  run = train.setup_run(config)
  step = train.jit_train_step(run)
  batch = parallel_lib.to_global(
      batch_lib.random_batch(run.layout, config.data.batch_size),
      parallel_lib.batch_sharded(run.mesh))
  leaves = jax.tree.leaves(run.create_state(_intention_points(config)))
  leaves, metrics = step(leaves, batch)
  jax.block_until_ready(metrics)
  t0 = time.perf_counter()
  for _ in range(steps):
    leaves, metrics = step(leaves, batch)
  jax.block_until_ready(metrics)
  return (time.perf_counter() - t0) / steps


def _intention_points(config: ml_collections.ConfigDict):
  """Stand-in intention points of the decoder's shape (the timing does not depend on them)."""
  from pnf_jax.models import factory  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  if not factory.uses_intention_points(config.model):
    return None
  from pnf_jax.metrics.womd import config as metrics_config  # pylint: disable=g-import-not-at-top
  types = len(metrics_config.REPORTED_TYPES)
  return np.random.default_rng(0).normal(
      size=(types, config.model.decoder.num_modes, 2)).astype(np.float32) * 20


def dry_run(runs: Sequence[PlannedRun], parallel: int, timing_steps: int = 3,
            in_process: bool = False, log: Callable[[str], None] = print,
            step_seconds: Callable[[PlannedRun], float] | None = None) -> float:
  """Prints every run (finished, resumable at step N, or new) and the suite's cost: the
  steps left x the step time of each model, timed on random batches (one child per model,
  or in this process; `step_seconds(run)` replaces the timing); returns the estimated
  seconds. Evaluations and start-up are not in the estimate."""
  def timed(run: PlannedRun) -> float:
    timing = functools.partial(time_train_step, steps=timing_steps)
    return (timing(run.config.to_dict()) if in_process else
            processes.call_in_child("timing", timing, run.config.to_dict())[0])

  step_seconds = step_seconds or timed
  kinds: dict[tuple, PlannedRun] = {}
  for run in runs:
    kinds.setdefault((run.row.model, run.config.model.pnf.enabled), run)
  step_s = {kind: step_seconds(run) for kind, run in kinds.items()}
  total = 0.0
  log(f"{'run':<34}{'status':<22}{'steps left':>11}{'s/step':>9}{'estimate':>10}")
  for run in runs:
    steps = run.config.train.num_steps
    if finished(run):
      status, left = "finished", 0
    else:
      at = latest_checkpoint(run)
      status, left = (f"resumes at step {at}", steps - at) if at else ("new", steps)
    s = step_s[(run.row.model, run.config.model.pnf.enabled)]
    total += left * s
    log(f"{run.name:<34}{status:<22}{left:>11}{s:>9.4f}{_minutes(left * s):>10}")
  wall = total / max(parallel, 1)
  log(f"{len(runs)} runs; training alone about {_minutes(total)} of one run's time, "
      f"{_minutes(wall)} with {max(parallel, 1)} at a time (evaluations and start-up not "
      "counted)")
  return wall


def _minutes(seconds: float) -> str:
  return f"{seconds / 60:.1f} min"
