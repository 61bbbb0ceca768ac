"""nuScenes loader throughput beside WOMD's: conversion, preprocessing and reading.

  python bench/nuscenes.py [--nuscenes_root DIR --nuscenes_version v1.0-mini]
                           [--batches 1000] [--repeats 3] [--womd_copies N]

Without a tree it writes the tests' nuScenes-format tree (tests/data/nuscenes_tree.py, 30
scenes of 80 samples, half in the train split: a synthetic tree, not nuScenes data) and reads
it with the real devkit. Prints the conversion's records/s (devkit queries and map sampling,
once per tree), then, from preprocessed shards (`data.preprocessed_dir`), the records and
examples (targets) per second of the nuScenes records, packed as configs/nuscenes_wayformer.py
reads them (`data.pack_targets`) and unpacked, and of the real WOMD fixture repeated into as
many examples (bench/input_pipeline.py), `--repeats` rounds one after another, with the
machine.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import tempfile
import time

import tensorflow as tf

# The repository root instead of this script's folder, whose name would shadow the devkit's
# `nuscenes` package.
sys.path[0] = str(pathlib.Path(__file__).resolve().parents[1])

from bench import input_pipeline  # noqa: E402
from pnf_jax.data import files as files_lib  # noqa: E402
from pnf_jax.data import pipeline  # noqa: E402
from pnf_jax.data import preprocessed as preprocessed_lib  # noqa: E402
from pnf_jax.data import records as records_lib  # noqa: E402
from pnf_jax.data.nuscenes import convert, tree as tree_lib  # noqa: E402


def _preprocessed(files, cfg) -> tuple[list[str], float]:
  """(the preprocessed files of `files`, the seconds their build took)."""
  layout = pipeline.layout_from_config(cfg)
  start = time.perf_counter()
  paths, _ = pipeline.preprocess_shards(files, cfg, layout, sidecar_dir=None,
                                        stats=records_lib.PipelineStats())
  return paths, time.perf_counter() - start


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument("--nuscenes_root", default="")
  parser.add_argument("--nuscenes_version", default="v1.0-trainval")
  parser.add_argument("--scenes", type=int, default=30, help="scenes of the synthetic tree")
  parser.add_argument("--samples", type=int, default=80, help="samples per synthetic scene")
  parser.add_argument("--batches", type=int, default=1000,
                      help="batches timed per read (a few seconds: shorter reads are noisy)")
  parser.add_argument("--batch_size", type=int, default=8,
                      help="WOMD scenarios per batch (bench/input_pipeline.py's); nuScenes "
                      "batches hold as many target slots")
  parser.add_argument("--repeats", type=int, default=3,
                      help="rounds of every read, one after another (the host's noise)")
  parser.add_argument("--womd_copies", type=int, default=0,
                      help="WOMD scenarios read (multiple of 8); 0: as many examples as nuScenes")
  parser.add_argument("--num_targets", type=int, default=4,
                      help="challenge instances per nuScenes record (configs/nuscenes_wayformer.py)")
  args = parser.parse_args()
  tmp = tempfile.TemporaryDirectory()
  root = args.nuscenes_root
  source = f"{root} ({args.nuscenes_version})"
  if not root:
    from tests.data import nuscenes_tree  # pylint: disable=g-import-not-at-top
    root = os.path.join(tmp.name, "tree")
    nuscenes_tree.write_tree(root, version=args.nuscenes_version, num_scenes=args.scenes,
                             samples_per_scene=args.samples)
    source = (f"the tests' synthetic nuScenes-format tree, {args.scenes} scenes x "
              f"{args.samples} samples ({args.nuscenes_version})")
  print(f"machine: {platform.machine()} {platform.processor() or ''} cores={os.cpu_count()} "
        f"tf={tf.__version__}")
  print(f"nuScenes: {source}; batches of {args.batch_size * 8} target slots; layout: 32 agents, 256 polylines x 20 points, "
        f"{args.num_targets} targets per nuScenes record, 8 per WOMD scenario")

  start = time.perf_counter()
  tree = tree_lib.open_tree(root, args.nuscenes_version)
  opened = time.perf_counter() - start
  converter = convert.SplitConverter(tree, targets_per_record=args.num_targets,
                                     num_roadgraph_samples=20000,
                                     map_radius_m=100.0)
  out = os.path.join(tmp.name, "converted")
  train_split = tree_lib.splits_of(args.nuscenes_version)[0]
  start = time.perf_counter()
  done = converter.write_split(train_split, out, num_shards=8, settings={}, progress=False)
  converted = time.perf_counter() - start
  print(f"devkit load {opened:.1f} s; conversion of {train_split}: {done['records']} records "
        f"({done['challenge_tokens']} instances, {done['challenge_tokens'] / done['records']:.2f} "
        f"per record) in {converted:.1f} s "
        f"({done['records'] / converted:.1f} records/s, map sampling included)")

  nus_files = files_lib.list_shards(os.path.join(out, f"{train_split}.tfrecord-*"))
  # nuScenes as configs/nuscenes_wayformer.py reads it (packed rows), and unpacked (a sample's
  # records a row each); WOMD's scenarios are full in the fixture, and unpacked as WOMD's
  # config reads them. Batches of as many target slots: a nuScenes record has fewer.
  reads = [("nuScenes packed", nus_files, "nuscenes", args.num_targets, True),
           ("nuScenes", nus_files, "nuscenes", args.num_targets, False)]
  built = {}
  for name, files, dataset, targets, pack in reads:
    cfg = input_pipeline.default_data_config(
        dataset=dataset, num_targets=targets, batch_size=max(1, args.batch_size * 8 // targets),
        preprocessed_dir=os.path.join(tmp.name, "pre"), pack_targets=pack)
    built[name] = (cfg,) + _preprocessed(files, cfg)
  # WOMD: the real fixture (8 targets) repeated into as many examples as the nuScenes split
  # holds, each dataset in the bytes it needs for them.
  womd_cfg = input_pipeline.default_data_config(
      num_targets=8, batch_size=args.batch_size, preprocessed_dir=os.path.join(tmp.name, "pre"))
  copies = args.womd_copies or max(64, 8 * round(done["challenge_tokens"] / 8 / 8))
  womd_files = input_pipeline.repeated_fixture(pathlib.Path(tmp.name), copies=copies, shards=8)
  size = lambda name: sum(os.path.getsize(p) for p in built[name][1]) / 1e9  # noqa: E731
  womd_bytes = copies * preprocessed_lib.record_bytes(pipeline.layout_from_config(womd_cfg))
  print(f"preprocessed: nuScenes {size('nuScenes packed'):.2f} GB packed, "
        f"{size('nuScenes'):.2f} GB unpacked; WOMD: the real fixture x{copies} in 8 shards "
        f"({copies * 8} examples, {womd_bytes / 1e9:.2f} GB)")
  built["WOMD"] = (womd_cfg,) + _preprocessed(womd_files, womd_cfg)
  slots = {"nuScenes packed": args.num_targets, "nuScenes": args.num_targets, "WOMD": 8}

  rows = []
  settings = ((1, 1), (-1, max(2, os.cpu_count() or 2)))
  for _ in range(args.repeats):
    for name, (cfg, paths, seconds) in built.items():
      for calls, threads in settings:
        cfg.num_parallel_calls = calls
        scen, ex = input_pipeline.measure(paths, cfg, args.batches, threads, True)
        rows.append((name, len(paths), seconds, calls, threads, scen, ex))
  print(f"{'records':>15} {'preprocess (s)':>17} {'map calls':>10} {'tf threads':>11} "
        f"{'records/s':>10} {'slots/s':>9} {'filled':>7} {'examples/s':>11}")
  for name, _, seconds, calls, threads, scen, ex in rows:
    print(f"{name:>15} {seconds:>17.1f} {'auto' if calls < 0 else calls:>10} {threads:>11} "
          f"{scen:>10.1f} {scen * slots[name]:>9.0f} {ex / (scen * slots[name]):>7.0%} "
          f"{ex:>11.1f}")
  per_round = len(built) * len(settings)
  best = {name: [max(r[6] for r in rows[k * per_round:(k + 1) * per_round] if r[0] == name)
                 for k in range(args.repeats)] for name in built}
  for name in ("nuScenes packed", "nuScenes"):
    pairs = ", ".join(f"{n:.0f} vs {w:.0f} ({n / w:.2f}x)"
                      for n, w in zip(best[name], best["WOMD"]))
    print(f"examples/s, best setting per repeat, {name} vs WOMD: {pairs}")


if __name__ == "__main__":
  main()
