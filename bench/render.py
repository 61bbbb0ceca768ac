"""Image rendering for the MLLM: bird's-eye-view images/s at the requests' size, PNG included.

  python bench/render.py [--scenarios 32] [--size 512] [--workers 2]

Renders the VSA images (one per request, the request's agents numbered) and the SC image of
every record of a synthetic shard (labelled SYNTHETIC) and of the real WOMD record in
../shared (when present), in one process and in `--workers` processes (the way a precompute
over many shards spreads). Baseline beside it: the PNG encode alone of the same images, the
part of the cost no renderer can avoid. The goal is >= 50 images/s on 2 cores at 512 x 512.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import pathlib
import platform
import sys
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from pnf_jax.data.synthetic import config as synthetic_config  # noqa: E402
from pnf_jax.data.synthetic import writer  # noqa: E402
from pnf_jax.mllm import annotate, config  # noqa: E402
from pnf_jax.mllm.images import bev, codec  # noqa: E402

WOMD = (pathlib.Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "womd"
        / "motion_data_one_example.tfrecord")


def _jobs(shard: str, size: int):
  """(record, slots) of every request the precompute plans for the shard (SC: slots = ())."""
  c = config.get_mllm_config()
  c.bev.size_px = size
  arrays = annotate.read_shard_arrays(shard)
  planned = annotate.plan_requests(shard, arrays, c)  # text only: just the agent lists
  return [(p.record, p.request.agent_slots) for p in planned]


def _render_all(shard: str, size: int, jobs, encode_only: bool = False) -> tuple[int, float, int]:
  """(images, seconds, bytes) rendering `jobs` of `shard` in this process; `encode_only`
  times the PNG encoding of the same pixels (rendered before the clock starts)."""
  settings = bev.BevSettings(size_px=size)
  src = bev.BevImages(settings)
  arrays = src.scenes.get(shard)  # reading the shard is not rendering: outside the clock
  pixels = []
  if encode_only:
    for record, slots in jobs:
      view = bev.view_for(arrays, record, 10, slots, settings)
      pixels.append(bev.render(arrays, record, 10, view, settings, highlight=slots))
  t0 = time.perf_counter()
  nbytes = 0
  for i, (record, slots) in enumerate(jobs):
    if encode_only:
      nbytes += len(codec.encode_png(pixels[i]))
      continue
    im = (src.vsa_images(shard, record, "", slots, 10) if slots else
          src.sc_images(shard, record, "", 10))
    nbytes += len(im.data[0])
  return len(jobs), time.perf_counter() - t0, nbytes


def _worker(args):
  shard, size, jobs, encode_only = args
  return _render_all(shard, size, jobs, encode_only)


def _parallel(shard: str, size: int, jobs, workers: int, encode_only: bool = False):
  parts = [jobs[i::workers] for i in range(workers)]
  # Spawned, not forked: a fork of a process that has started TensorFlow's threads can hang.
  ctx = multiprocessing.get_context("spawn")
  with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
    list(pool.map(_worker, [(shard, size, p[:1], encode_only) for p in parts]))  # warm up
    t0 = time.perf_counter()
    out = list(pool.map(_worker, [(shard, size, p, encode_only) for p in parts]))
    wall = time.perf_counter() - t0
  return sum(o[0] for o in out), wall, sum(o[2] for o in out)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--scenarios", type=int, default=32)
  ap.add_argument("--size", type=int, default=512)
  ap.add_argument("--workers", type=int, default=2)
  args = ap.parse_args()
  tmp = tempfile.mkdtemp(prefix="bench_render_")
  cfg = synthetic_config.get_synthetic_config()
  (syn,) = writer.write_dataset(tmp, "validation", args.scenarios, 1, 0, cfg, num_workers=1)
  data = [("synthetic (SYNTHETIC)", syn)]
  if WOMD.exists():
    data.append(("real WOMD record", str(WOMD)))
  print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"{args.size}x{args.size} px")
  print("| data | requests | 1 process img/s | PNG encode alone img/s | "
        f"{args.workers} processes img/s | KB/img |")
  print("|---|---|---|---|---|---|")
  for name, shard in data:
    jobs = _jobs(shard, args.size)
    if len(jobs) < 64:  # a one-record file: repeat its requests for a stable rate
      jobs = (jobs * (64 // len(jobs) + 1))[:64]
    _render_all(shard, args.size, jobs[:2])  # warm up (fonts, imports)
    n, sec, nbytes = _render_all(shard, args.size, jobs)
    _, enc_sec, _ = _render_all(shard, args.size, jobs, encode_only=True)
    pn, psec, _ = _parallel(shard, args.size, jobs, args.workers)
    print(f"| {name} | {n} | {n / sec:.0f} | {n / enc_sec:.0f} | {pn / psec:.0f} | "
          f"{nbytes / n / 1024:.0f} |")


if __name__ == "__main__":
  main()
