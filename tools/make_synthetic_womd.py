"""Generates a synthetic WOMD-format dataset (tf.Example shards + hidden variables).

  python tools/make_synthetic_womd.py --out /tmp/syn --num_scenarios 1000 --num_shards 8 \
      --seed 0 --split train [--workers 2] [--num_roadgraph_samples 20000] [--future_seed K]

Writes DIR/{split}.tfrecord-XXXXX-of-YYYYY and DIR/{split}.tfrecord-XXXXX-of-YYYYY.hidden.jsonl.
The data is synthetic (scenario ids start with "syn"); label any result on it as such.
Train and validation use disjoint seeds for the same --seed. Re-running keeps finished shards
when DIR/{split}.settings.json matches the arguments; a folder made with other settings is
refused (exit status 2), never mixed.
--future_seed K re-rolls every random choice that acts after the current step: two datasets of
one --seed and different K have the same histories byte for byte and different futures, so
anything that only sees the present (the simulated MLLM's sidecars) must come out identical.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import tqdm  # noqa: E402

from pnf_jax import cli  # noqa: E402
from pnf_jax.data.synthetic import config as config_lib  # noqa: E402
from pnf_jax.data.synthetic import hidden, writer  # noqa: E402


@cli.user_errors_as_one_line("make_synthetic_womd")
def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", required=True, help="output directory")
  p.add_argument("--num_scenarios", type=int, required=True)
  p.add_argument("--num_shards", type=int, default=1)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--split", choices=sorted(writer.SPLIT_CODES), default="train")
  p.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 8),
                 help="generator processes (default: the CPU count, at most 8)")
  p.add_argument("--num_roadgraph_samples", type=int, default=None,
                 help="roadgraph length per record (20000 = v1.0/v1.1 layout, 30000 = v1.2+)")
  p.add_argument("--future_seed", type=int, default=-1,
                 help="re-roll what happens after the current step with this seed (-1: off)")
  args = p.parse_args(argv)
  cfg = config_lib.get_synthetic_config()
  cfg.future_seed = args.future_seed
  if args.num_roadgraph_samples:
    cfg.num_roadgraph_samples = args.num_roadgraph_samples
  writer.scenario_id(args.split, args.seed, max(args.num_scenarios - 1, 0))  # fails early if too long
  shards = [os.path.join(args.out, writer.shard_name(args.split, k, args.num_shards))
            for k in range(max(args.num_shards, 0))]
  kept = sum(os.path.exists(s) and os.path.exists(hidden.hidden_path(s)) for s in shards)
  start = time.time()
  try:
    with tqdm.tqdm(total=args.num_scenarios, unit="scenario",
                   desc=f"synthetic {args.split}") as bar:
      paths = writer.write_dataset(args.out, args.split, args.num_scenarios, args.num_shards,
                                   args.seed, cfg, num_workers=args.workers, progress=bar.update)
  except ValueError as e:  # bad counts, or a folder made with other settings
    print(f"make_synthetic_womd: error: {e}", file=sys.stderr)
    return 2
  took = time.time() - start
  note = f"; {kept} finished shards of an earlier run with the same settings kept" if kept else ""
  print(f"{args.num_scenarios} synthetic scenarios in {len(paths)} shards in {args.out} "
        f"({len(paths) - kept} shards written in {took:.1f} s{note})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
