r"""Preprocesses training shards ahead of training: what a run with `data.preprocessed_dir`
does at its start (pnf_jax/data/preprocessed.py), for a CPU machine to do before the run.

  python tools/preprocess.py --config=configs/womd_wayformer.py \
    --config.data.train_files='/data/womd/training/training_tfexample.tfrecord-*' \
    --config.data.sidecar_dir=/data/womd/sidecars/gemini_k0 \
    --config.data.preprocessed_dir=/data/womd/preprocessed [--shard_index=I --shard_count=N]

Give the config and overrides the training run will get: the files are named by its layout
and parse settings (with `:baseline`, no MLLM multi-hots and no sidecars), so that run then
builds nothing. --shard_index / --shard_count split the shards round-robin over several
machines; a rerun builds only what is missing or stale.
"""

from __future__ import annotations

import os
import time

from absl import app, flags
from ml_collections import config_flags

from pnf_jax import cli
from pnf_jax.data import files as files_lib
from pnf_jax.data import pipeline
from pnf_jax.data import records as records_lib
from pnf_jax.train import train

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.",
                                          lock_config=True)
_SHARD_INDEX = flags.DEFINE_integer("shard_index", 0, "Which share of the shards to build.")
_SHARD_COUNT = flags.DEFINE_integer("shard_count", 1, "How many shares the shards are split in.")


@cli.user_errors_as_one_line("preprocess")
def main(argv):
  del argv
  config = _CONFIG.value
  if config is None or not config.data.train_files or not config.data.preprocessed_dir:
    raise app.UsageError("give --config, --config.data.train_files and "
                         "--config.data.preprocessed_dir")
  data = config.data
  use_mllm = config.model.pnf.enabled
  if use_mllm and not data.sidecar_dir:
    raise ValueError("PnF is enabled: give --config.data.sidecar_dir (the MLLM sidecars "
                     "to join), or preprocess for the baseline (configs/...py:baseline)")
  layout = train.batch_layout(config)
  files = pipeline.process_files(files_lib.list_shards(data.train_files), _SHARD_INDEX.value,
                                 _SHARD_COUNT.value)
  pipeline.resolve_roadgraph_samples(data)
  records_lib.check_first_record(files[0], data.num_roadgraph_samples, timing=layout.timing)
  stats = records_lib.PipelineStats()
  start = time.perf_counter()
  paths, records = pipeline.preprocess_shards(
      files, data, layout, sidecar_dir=data.sidecar_dir if use_mllm else None, stats=stats)
  rows = "packed rows" if data.get("pack_targets") else "scenarios"
  print(f"{len(paths)} shards, {records} {rows} ready in {os.path.dirname(paths[0])} "
        f"({time.perf_counter() - start:.1f} s); {stats.corrupt_records} corrupt records skipped")


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("preprocess"))
