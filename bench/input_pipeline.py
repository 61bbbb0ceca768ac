"""Input-pipeline throughput: read + parse + agent-centric transform, in scenarios/s.

  python bench/input_pipeline.py [--data GLOB] [--batches 30] [--shuffle_buffer 256]

Without --data it writes the real WOMD fixture (shared/fixtures/womd), repeated, into 8 shards
in a temporary folder. Preprocesses those shards (`data.preprocessed_dir`), timing it, then
prints a table per (map threads, tf.data threads) setting, reading the raw shards and the
preprocessed ones, and the peak RSS of the process, with the machine.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import resource
import tempfile
import time

import ml_collections
import tensorflow as tf

from pnf_jax.data import files as files_lib
from pnf_jax.data import pipeline
from pnf_jax.data import records as records_lib

FIXTURE = (pathlib.Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "womd" /
           "motion_data_one_example.tfrecord")


def default_data_config(**overrides) -> ml_collections.ConfigDict:
  cfg = dict(num_roadgraph_samples=20000, num_targets=8, num_agents=32, num_polylines=256,
             points_per_polyline=20, batch_size=8, eval_batch_size=8, shuffle_buffer=256, seed=0,
             skip_corrupt=False, parse_batch_size=8, num_parallel_calls=-1,
             cache_examples=False, preprocessed_dir="")
  cfg.update(overrides)
  return ml_collections.ConfigDict(cfg)


def repeated_fixture(root: pathlib.Path, copies: int, shards: int) -> list[str]:
  raw = next(iter(tf.data.TFRecordDataset(str(FIXTURE)))).numpy()
  paths = []
  for s in range(shards):
    path = root / f"bench.tfrecord-{s:05d}-of-{shards:05d}"
    with tf.io.TFRecordWriter(str(path)) as w:
      for _ in range(copies // shards):
        w.write(raw)
    paths.append(str(path))
  return paths


def measure(files, cfg, batches: int, threads: int, preprocessed: bool) -> tuple[float, float]:
  layout = pipeline.layout_from_config(cfg)
  ds = pipeline.build_dataset(files, cfg, layout, training=True, seed=0, threadpool_size=threads,
                              source="preprocessed" if preprocessed else "raw")
  it = ds.as_numpy_iterator()
  for _ in range(3):  # warm-up: tracing, file opening, shuffle-buffer fill
    next(it)
  start = time.perf_counter()
  examples = 0
  for _ in range(batches):
    fields, _ = next(it)
    examples += int(fields["targets/valid"].sum())
  elapsed = time.perf_counter() - start
  return batches * cfg.batch_size / elapsed, examples / elapsed


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument("--data", default="")
  parser.add_argument("--batches", type=int, default=30)
  parser.add_argument("--shuffle_buffer", type=int, default=256)
  args = parser.parse_args()
  tmp = tempfile.TemporaryDirectory()
  files = (files_lib.list_shards(args.data) if args.data
           else repeated_fixture(pathlib.Path(tmp.name), copies=64, shards=8))
  source = args.data or f"real WOMD fixture x64 in 8 shards ({FIXTURE.name})"
  print(f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
        f"tf={tf.__version__}")
  print(f"data: {source}; batch 8 scenarios; layout: 32 agents, 256 polylines x 20 points")
  # The same shards preprocessed (data.preprocessed_dir): built once, timed, then read.
  cfg = default_data_config(preprocessed_dir=os.path.join(tmp.name, "preprocessed"))
  layout = pipeline.layout_from_config(cfg)
  start = time.perf_counter()
  preprocessed, count = pipeline.preprocess_shards(files, cfg, layout, sidecar_dir=None,
                                                   stats=records_lib.PipelineStats())
  build = time.perf_counter() - start
  print(f"preprocessing {count} scenarios: {build:.1f} s ({count / build:.1f} scenarios/s), "
        f"{sum(os.path.getsize(p) for p in preprocessed) / count / 1e6:.2f} MB per scenario")
  print(f"{'source':>13} {'map calls':>10} {'tf threads':>11} {'scenarios/s':>12} "
        f"{'examples/s':>11}")
  cores = os.cpu_count() or 1
  settings = sorted({(1, 1), (1, 2), (2, 2), (-1, max(2, cores))} | ({(-1, cores)} if cores > 2 else set()))
  for calls, threads in settings:
    for source, paths in (("raw", files), ("preprocessed", preprocessed)):
      cfg = default_data_config(num_parallel_calls=calls, shuffle_buffer=args.shuffle_buffer)
      scen, ex = measure(paths, cfg, args.batches, threads, source == "preprocessed")
      print(f"{source:>13} {'auto' if calls < 0 else calls:>10} {threads:>11} {scen:>12.1f} "
            f"{ex:>11.1f}")
  peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
  print(f"peak RSS of this process (shuffle buffer {args.shuffle_buffer}): {peak:.2f} GB")


if __name__ == "__main__":
  main()
