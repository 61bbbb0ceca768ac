r"""The paper's experiments by one command: every row of a suite, then its tables and figures.

  python -m pnf_jax.experiments --suite=paper --workdir=DIR --seeds=0,1,2 --parallel=2
  python -m pnf_jax.experiments --suite=smoke --workdir=DIR          # every table, tiny runs
  python -m pnf_jax.experiments --suite=paper --workdir=DIR --dry_run  # the runs and their cost
  python -m pnf_jax.experiments --suite=paper --workdir=DIR --tables_only  # finished runs only
  # real WOMD: the data as for pnf_jax.main, the sidecars of answers 0, 1, 2 s old in DIR/k0..k2
  python -m pnf_jax.experiments --suite=paper --workdir=DIR \
    --config.data.train_files=... --config.data.eval_files=... --config.data.test_files=... \
    --sidecar_root=/data/womd/sidecars/gemini

The config and its overrides are as for `pnf_jax.main` (with no training data, the synthetic
demo's dataset and simulated answers). Writes DIR/runs/<row>/seed_<s>/ (one training run each,
skipped when finished, resumed when killed), DIR/paper_tables.md, DIR/paper_results.json and
DIR/figures/*.png (pnf_jax/experiments/results.py); `--docs_out=docs/results.md` also writes
the tables there with the date, machine and commit, and its figures beside it.
"""

from __future__ import annotations

import os

from absl import app
from absl import flags
from ml_collections import config_flags

from pnf_jax import cli
from pnf_jax.train import host_memory

_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "..", "..", "configs", "womd_wayformer.py"),
    "The experiment's config file (Wayformer's), e.g. configs/womd_wayformer.py[:variant].",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "The suite's folder.", required=True)
_SUITE = flags.DEFINE_enum("suite", "paper", ["paper", "smoke"], "Which rows (suites.py).")
_SEEDS = flags.DEFINE_list("seeds", ["0"], "Training seeds (parameters and data order).")
_MODELS = flags.DEFINE_list("models", ["wayformer", "motionlm"], "Table 1's models.")
_PARALLEL = flags.DEFINE_integer(
    "parallel", 1, "Runs at a time, each in its own process. On a CPU-only host a core per "
    "run (the demo's small step uses about one); on an accelerator the runs share its memory.")
_DRY_RUN = flags.DEFINE_bool("dry_run", False, "List the runs and their cost; train nothing.")
_TABLES_ONLY = flags.DEFINE_bool("tables_only", False, "Train nothing: the tables of the runs "
                                 "finished so far.")
_SIDECAR_ROOT = flags.DEFINE_string(
    "sidecar_root", "", "Real data: the PnF rows' sidecars, DIR/k0, DIR/k1, DIR/k2 (answers "
    "made with tools/annotate.py --mllm.time_offset_s=0, 1, 2).")
_HARDEST = flags.DEFINE_float("hardest_fraction", 0.1, "The hardest split's share.")
_DOCS_OUT = flags.DEFINE_string("docs_out", "", "Also write the tables here (docs/results.md).")


@cli.user_errors_as_one_line("pnf_jax.experiments")
def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  host_memory.retain_freed_memory_on_cpu()
  # pylint: disable=g-import-not-at-top
  from pnf_jax.experiments import run, runner
  path, _, variant = flags.FLAGS["config"].config_filename.partition(":")
  try:
    seeds = [int(s) for s in _SEEDS.value]
  except ValueError:
    raise ValueError(f"--seeds={','.join(_SEEDS.value)}: a list of integers") from None
  if _PARALLEL.value < 1:
    raise ValueError(f"--parallel={_PARALLEL.value}: at least 1")
  run.run_suite(
      runner.Experiment(config_file=path, variant=variant,
                        overrides=config_flags.get_override_values(flags.FLAGS["config"]),
                        sidecar_root=_SIDECAR_ROOT.value),
      _SUITE.value, seeds, tuple(_MODELS.value), _WORKDIR.value, parallel=_PARALLEL.value,
      dry_run=_DRY_RUN.value, tables_only=_TABLES_ONLY.value, hardest_fraction=_HARDEST.value,
      docs_out=_DOCS_OUT.value)


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("pnf_jax.experiments"))
