r"""MLLM precompute: annotate WOMD (or synthetic) shards and write aligned sidecar shards.

  # synthetic data, simulated backend (no model is called; labelled SIMULATED):
  python tools/annotate.py --input='DIR/training.tfrecord-*' --sidecar_dir=DIR/mllm_simulated_k0
  # a real endpoint (key from the environment), dry run first:
  python tools/annotate.py --input='...' --sidecar_dir=... --mllm.backend=gemini \
      --mllm.model=<model id> --mllm.pricing.input_per_mtok=... --dry_run
  # latency study: --mllm.time_offset_s=1 (or 2) into its own --sidecar_dir
  # offline re-run from the cache only: --mllm.backend=replay --mllm.replay_backend=gemini

Every `config.mllm` field can be overridden as --mllm.<field>=... (pnf_jax/mllm/config.py).
The sidecar of INPUT_DIR/x.tfrecord-00000-of-00010 is SIDECAR_DIR/mllm-x.tfrecord-00000-of-00010;
answers are cached in SIDECAR_DIR/mllm_cache.sqlite (or --mllm.cache_path): re-running the same
command after a crash or a stop continues, and a finished job makes no request.
Exit status: 0 finished; 3 stopped early (cost ceiling, quota, interrupt: re-run to continue);
1 an error.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from pnf_jax import cli  # noqa: E402
from pnf_jax.data import files  # noqa: E402
from pnf_jax.mllm import annotate as annotate_lib  # noqa: E402
from pnf_jax.mllm import config as config_lib  # noqa: E402

_MLLM = cli.define_config_dict("mllm", config_lib.get_mllm_config(), "annotate")
_INPUT = flags.DEFINE_string("input", None, "Input shards: a path, glob or comma list.",
                             required=True)
_SIDECAR_DIR = flags.DEFINE_string("sidecar_dir", None, "Output folder for the sidecars.",
                                   required=True)
_DRY_RUN = flags.DEFINE_bool("dry_run", False, "Count requests, tokens and cost; send nothing.")
_MAX_COST = flags.DEFINE_float("max_cost", None, "USD ceiling for this run's new requests "
                               "(same as --mllm.max_cost; 0 = none).")

EXIT_STOPPED = 3


@cli.user_errors_as_one_line("annotate")
def main(argv):
  del argv
  c = _MLLM.value
  if _MAX_COST.value is not None:
    c.max_cost = _MAX_COST.value
  shards = files.list_shards(_INPUT.value)
  report = annotate_lib.annotate(shards, _SIDECAR_DIR.value, c, dry_run=_DRY_RUN.value)
  print(report.table(), flush=True)
  if report.dry_run:
    return 0
  if report.stopped or report.shards_incomplete:
    print(f"stopped early: {report.stopped or 'incomplete shards'}; re-run the same command "
          "to continue (finished answers are cached)", file=sys.stderr)
    return EXIT_STOPPED
  return 0


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("annotate"))
