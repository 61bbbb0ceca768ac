"""Benchmark: WOMD metric throughput (scenarios/s) on realistic shapes, numpy vs jitted JAX.

Shapes: 8 targets (groups), 128 agents, 6 modes, 16 steps at 2 Hz; the synthetic scenes put
128 agents in a 120 m square (denser than WOMD, so the overlap test is not flattered).
Prints a table with the machine; numbers on a shared machine are noisy.

  python bench/metrics.py [--batch 64] [--batches 8]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from pnf_jax.metrics.womd import groups as womd_groups, inputs as womd_inputs
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator

VAL_SCENARIOS = 44_097  # WOMD v1.1 validation


def synthetic_inputs(batch: int, seed: int, targets=8, agents=128, modes=6) -> dict:
  rng = np.random.default_rng(seed)
  b, a = batch, agents
  pos = rng.uniform(-60, 60, (b, a, 1, 2))
  head = rng.uniform(-np.pi, np.pi, (b, a, 1))
  speed = rng.uniform(0, 15, (b, a, 1))
  t = (np.arange(91) - 10)[None, None, :] * 0.1
  direction = np.stack([np.cos(head), np.sin(head)], -1)
  xy = pos + (speed * t)[..., None] * direction
  gt = np.zeros((b, a, 91, 7), np.float32)
  gt[..., :2] = xy
  gt[..., 2], gt[..., 3], gt[..., 4] = 4.5, 2.0, np.broadcast_to(head, (b, a, 91))
  gt[..., 5:7] = np.broadcast_to((speed[..., None] * direction), (b, a, 91, 2))
  valid = rng.random((b, a, 91)) > 0.05
  idx = np.stack([rng.permutation(a)[:targets] for _ in range(b)])[..., None]
  truth = np.take_along_axis(gt[:, :, 15::5, :2], idx[..., None], axis=1)  # [B,T,16,2]
  pred = truth[:, :, None, None] + rng.normal(0, 2.0, (b, targets, modes, 1, 16, 2))
  return {"prediction_trajectory": pred.astype(np.float32),
          "prediction_score": rng.random((b, targets, modes)).astype(np.float32),
          "ground_truth_trajectory": gt, "ground_truth_is_valid": valid,
          "prediction_ground_truth_indices": idx.astype(np.int32),
          "prediction_ground_truth_indices_mask": np.ones((b, targets, 1), bool),
          "object_type": rng.integers(1, 4, (b, a)).astype(np.int32),
          "object_id": np.broadcast_to(np.arange(a, dtype=np.int32), (b, a)).copy()}


def run(batch: int, batches: int) -> None:
  data = [synthetic_inputs(batch, s) for s in range(batches)]
  ids = [[f"{s}-{i}" for i in range(batch)] for s in range(batches)]
  rows = []

  def numpy_step(d):
    return womd_groups.group_records(womd_inputs.resolve_inputs(np, **d), xp=np)

  jitted = jax.jit(lambda d: womd_groups.group_records(womd_inputs.resolve_inputs(jnp, **d),
                                                       xp=jnp))
  device_data = [jax.device_put(d) for d in data]
  t0 = time.perf_counter()
  jax.block_until_ready(jitted(device_data[0]))
  compile_s = time.perf_counter() - t0

  for name, step, inputs in (("numpy float64 (exact path)", numpy_step, data),
                             ("jax.jit float32", jitted, device_data)):
    acc = MotionMetricsAccumulator()
    t0 = time.perf_counter()
    for d, i in zip(inputs, ids):
      acc.add(step(d), i)
    t_batches = time.perf_counter() - t0
    t0 = time.perf_counter()
    acc.result()
    t_result = time.perf_counter() - t0
    n = batch * batches
    sps = n / t_batches
    # Pooling cost grows ~linearly with the number of groups: scale it to the val set.
    full = VAL_SCENARIOS / sps + t_result * VAL_SCENARIOS / n
    rows.append((name, sps, t_result, full))
  print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}; shared machine, noisy")
  print(f"batch {batch} scenarios x {batches} batches; 8 targets, 128 agents, 6 modes; "
        f"jit compile {compile_s:.1f} s (once)")
  print(f"| path | scenarios/s (per-batch part) | result() on {batch * batches} "
        f"scenarios (s) | est. 44k val set (s) |")
  print("|---|---|---|---|")
  for name, sps, tr, full in rows:
    print(f"| {name} | {sps:,.0f} | {tr:.3f} | {full:.1f} |")
  print(f"ratio jit/numpy per-batch throughput: {rows[1][1] / rows[0][1]:.2f}x")
  # Pooling at full scale: replicate the records to ~44k scenarios and time result().
  base = acc.records()
  copies = -(-VAL_SCENARIOS // (batch * batches))
  big = MotionMetricsAccumulator()
  ids_all = [s for i in ids for s in i]
  for c in range(copies):
    part = MotionMetricsAccumulator()
    for s in ids_all:
      part._index_of(f"{c}/{s}")  # pylint: disable=protected-access
    part._chunks.append(dict(base))  # pylint: disable=protected-access
    big.merge(part)
  t0 = time.perf_counter()
  big.result()
  t_big = time.perf_counter() - t0
  print(f"result() on {len(big.scenario_ids):,} scenarios ({len(big.records()['scenario']):,} "
        f"groups, replicated records): {t_big:.2f} s")


if __name__ == "__main__":
  parser = argparse.ArgumentParser()
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--batches", type=int, default=8)
  args = parser.parse_args()
  run(args.batch, args.batches)
