"""A suite from start to end: plan, annotate, train what is not finished, write the tables."""

from __future__ import annotations

import datetime
import os
import platform
import shutil
import subprocess
from typing import Any, Sequence

from pnf_jax import file_lock
from pnf_jax.experiments import results as results_lib
from pnf_jax.experiments import runner, suites
from pnf_jax.train import demo
from pnf_jax.train import host_memory
from pnf_jax.train import processes


def run_suite(experiment: runner.Experiment, suite_name: str, seeds: Sequence[int],
              models: Sequence[str], workdir: str, parallel: int = 1, dry_run: bool = False,
              hardest_fraction: float = 0.1, docs_out: str = "",
              step_seconds=None, tables_only: bool = False) -> dict[str, Any]:
  """Runs suite `suite_name` (see `python -m pnf_jax.experiments`); returns its results.

  parallel: runs at a time, each in a child process; 0 trains them in this process, one
  after another (notebooks, tests: a failure then raises).
  step_seconds: for `dry_run`, the seconds per step of a run instead of timing them.
  tables_only: train nothing; the tables of the runs finished so far (the others listed as
    missing), e.g. while the suite still runs elsewhere.
  Raises RuntimeError naming the runs that failed, after writing the tables of the others.
  """
  if not seeds or len(set(seeds)) != len(seeds):
    raise ValueError(f"seeds {list(seeds)}: a list of distinct seeds")
  smoke = suite_name == "smoke"
  base = runner.row_config(experiment, suites.Row("base", "base"), seeds[0], smoke)
  suite = suites.get_suite(suite_name, tuple(models),
                           base_accuracy=base.mllm.simulated.accuracy)
  workdir = os.path.abspath(workdir)
  runs, notes = runner.plan(experiment, suite, seeds, workdir, smoke=smoke)
  for note in notes:
    print(f"[experiments] {note}")
  if parallel > 1 and host_memory.accelerator_plugin_installed():
    # The runs share the accelerator: none may take most of its memory up front.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / parallel:.3f}")
  if dry_run:
    runner.dry_run(runs, parallel, in_process=parallel == 0, step_seconds=step_seconds)
    return {}
  failures = {}
  if not tables_only:
    os.makedirs(workdir, exist_ok=True)
    try:
      # One training command per suite folder: a second would train the same runs at once.
      with file_lock.exclusive(os.path.join(workdir, ".training.lock"), blocking=False):
        if not runner.uses_real_data(base):
          made = runner.prepare_sidecars(runs, in_process=parallel == 0)
          print(f"[experiments] simulated MLLM answers ready: {len(made)} settings",
                flush=True)
        failures = runner.run_all(runs, parallel)
    except file_lock.LockHeld:
      raise file_lock.LockHeld(f"another suite command is training in {workdir}; wait for it, "
                               "or read its tables meanwhile with --tables_only") from None
  runner.measure_gates(runs, results_lib.gate_rows(suite), in_process=parallel == 0)
  results = results_lib.build(suite, runs, seeds, hardest_fraction)
  real = runner.uses_real_data(base)
  dataset = (f"{base.data.dataset} ({base.data.test_files or base.data.eval_files})" if real
             else "synthetic WOMD-format data, simulated MLLM answers (SYNTHETIC)")
  split = "test" if base.data.test_files or not real else "validation"
  results["meta"] = {"dataset": dataset, "split": split, "label": "" if real else demo.label(base),
                     "date": datetime.date.today().isoformat(), "commit": _commit(),
                     "machine": _machine(), "workdir": workdir}
  paths = results_lib.write(results, workdir, dataset, split)
  if docs_out:
    write_docs(docs_out, paths, workdir, suite_name, seeds, results["meta"], tables_only)
  print(open(paths["markdown"], encoding="utf-8").read())
  print(f"[experiments] {paths['markdown']}, {paths['json']}")
  if failures:
    raise RuntimeError("runs failed (re-run to resume them):\n" + "\n".join(failures.values()))
  return results


def write_docs(out: str, paths: dict, workdir: str, suite_name: str, seeds: Sequence[int],
               meta: dict, tables_only: bool = False) -> None:
  """`out` (docs/results.md): how it was made, then paper_tables.md; the figures and
  paper_results.json copied into the folder of its name beside it (docs/results/)."""
  figures = os.path.splitext(os.path.abspath(out))[0]
  os.makedirs(figures, exist_ok=True)
  shutil.copy(paths["json"], figures)  # every number, for notebooks/03_results.ipynb
  markdown = open(paths["markdown"], encoding="utf-8").read()
  for key, path in paths.items():
    if key.startswith("figure_"):
      shutil.copy(path, figures)
      markdown = markdown.replace(f"]({os.path.relpath(path, workdir)})",
                                  f"]({os.path.basename(figures)}/{os.path.basename(path)})")
  header = (f"# Results of `python -m pnf_jax.experiments --suite={suite_name} "
            f"--seeds={','.join(str(s) for s in seeds)}`\n\n"
            f"Written by that command (`--docs_out`"
            + (", `--tables_only`: the runs finished by then" if tables_only else "")
            + f"), not by hand: {meta['date']}, commit {meta['commit']}, {meta['machine']}.\n\n")
  with open(out, "w", encoding="utf-8") as f:
    f.write(header + markdown)


def _commit() -> str:
  try:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, check=True, cwd=os.path.dirname(__file__)).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def _machine() -> str:
  return (f"{platform.processor() or platform.machine()}, {processes.usable_cores()} usable "
          f"cores, Python {platform.python_version()}")
