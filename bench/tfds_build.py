"""Building the womd_pnf TFDS dataset on Beam beside tools/preprocess.py, in scenarios/s.

  python bench/tfds_build.py [--workers 1,2] [--layout demo] [--copies 1,4] \
    [--mode multi_processing]

Both read the synthetic demo's training shards and sidecars (generated and annotated first if
missing, in $PNF_JAX_CACHE) at the layout's sizes with the MLLM multi-hots, in fresh processes,
so each figure includes its interpreter's start: `tfds build` with Beam's DirectRunner and N
workers (`--mode`: multi_processing, multi_threading or in_memory), and tools/preprocess.py (one tf.data pass in one
process). Each size in --copies links every shard (and its sidecar) that many times under new
names; the marginal rate between the smallest and largest size leaves the fixed start out.
Prints a table with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VARIANTS = {"demo": "demo", "tiny": "demo,tiny"}


def _demo_inputs(layout: str) -> tuple[str, str, int]:
  """(data dir, sidecar dir, training scenarios) of the demo at `layout`."""
  sys.path.insert(0, REPO)
  from configs import womd_wayformer  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import demo, sidecars  # pylint: disable=g-import-not-at-top
  config = womd_wayformer.get_config(VARIANTS[layout])
  splits = demo.ensure_dataset(config)
  return os.path.dirname(splits[0]), sidecars.ensure_sidecars(config, splits), \
      config.demo.num_train_scenarios


def _timed(command: list[str]) -> float:
  start = time.perf_counter()
  result = subprocess.run(command, cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"})
  if result.returncode:
    raise RuntimeError(f"{' '.join(command[:3])} failed:\n{result.stderr[-3000:]}")
  return time.perf_counter() - start


def _linked_inputs(data_dir: str, sidecar_dir: str, root: str, copies: int) -> tuple[str, str]:
  """(shard folder, sidecar folder) holding each training shard and sidecar `copies` times."""
  shards, sidecars = os.path.join(root, "shards"), os.path.join(root, "sidecars")
  os.makedirs(shards)
  os.makedirs(sidecars)
  names = sorted(n for n in os.listdir(data_dir)
                 if n.startswith("train.tfrecord-") and not n.endswith((".json", ".jsonl")))
  total = len(names) * copies
  for k in range(copies):
    for i, name in enumerate(names):
      new = f"train.tfrecord-{k * len(names) + i:05d}-of-{total:05d}"
      os.symlink(os.path.join(data_dir, name), os.path.join(shards, new))
      os.symlink(os.path.join(sidecar_dir, "mllm-" + name), os.path.join(sidecars, "mllm-" + new))
  return shards, sidecars


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--workers", default="1,2", help="Beam worker processes, a comma list")
  parser.add_argument("--layout", default="demo", choices=sorted(VARIANTS))
  parser.add_argument("--copies", default="1,4", help="sizes: copies of the training split")
  parser.add_argument("--mode", default="multi_processing",
                      choices=["multi_processing", "multi_threading", "in_memory"],
                      help="the DirectRunner's direct_running_mode")
  args = parser.parse_args()
  data_dir, sidecar_dir, count = _demo_inputs(args.layout)
  sizes = [int(c) for c in args.copies.split(",")]
  rows = []  # (build, copies, seconds)
  with tempfile.TemporaryDirectory() as tmp:
    for copies in sizes:
      root = os.path.join(tmp, f"x{copies}")
      shards, sidecars = _linked_inputs(data_dir, sidecar_dir, root, copies)
      for workers in (int(w) for w in args.workers.split(",")):
        config = {"name": f"bench_{args.layout}_{workers}", "layout": args.layout,
                  "mllm": True, "files": "synthetic", "sidecar_dir": sidecars}
        rows.append((f"tfds build, DirectRunner {args.mode}, {workers} worker(s)", copies,
                     _timed([
            "tfds", "build", "womd_pnf", "--imports=pnf_jax.data.tfds.womd_pnf",
            f"--config={json.dumps(config)}", f"--manual_dir={shards}",
            f"--data_dir={os.path.join(root, f'tfds{workers}')}",
            f"--beam_pipeline_options=direct_num_workers={workers},"
            f"direct_running_mode={args.mode}"])))
      rows.append(("tools/preprocess.py (one process)", copies, _timed([
          sys.executable, "tools/preprocess.py",
          f"--config=configs/womd_wayformer.py:{VARIANTS[args.layout]}",
          f"--config.data.train_files={shards}/train.tfrecord-*",
          f"--config.data.sidecar_dir={sidecars}",
          f"--config.data.preprocessed_dir={os.path.join(root, 'preprocessed')}"])))
  print(f"The synthetic demo's {count} training scenarios (SYNTHETIC) x {args.copies} copies, "
        f"{args.layout} layout, with MLLM multi-hots; {platform.processor() or platform.machine()}"
        f", {os.cpu_count()} CPUs, Python {platform.python_version()}\n")
  print("| build | scenarios | wall s | scenarios/s |\n|---|---|---|---|")
  for name, copies, seconds in rows:
    print(f"| {name} | {count * copies} | {seconds:.1f} | {count * copies / seconds:.0f} |")
  if len(sizes) > 1:
    print("\n| build | marginal scenarios/s (largest size less smallest) |\n|---|---|")
    for name in dict.fromkeys(n for n, _, _ in rows):
      (small, t_small), (large, t_large) = [(c, t) for n, c, t in rows if n == name and c in
                                            (min(sizes), max(sizes))]
      print(f"| {name} | {count * (large - small) / max(t_large - t_small, 1e-9):.0f} |")


if __name__ == "__main__":
  main()
