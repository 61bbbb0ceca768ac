r"""Benchmark: examples/s of the full training loop against the model-only train step.

The full loop is `train.train_and_evaluate` itself (tf.data input, device prefetch, jitted
step, logging, checkpoints), measured from its own `train/examples_per_sec` TensorBoard
scalars after the first (compiling) interval, twice: with the demo's in-memory cache of
transformed scenarios (`data.cache_examples`, what the demo runs) and without it (every batch
read, parsed and transformed, as on real WOMD). The model-only figure times the same jitted
step on one batch already on the devices, from the loop's initial state, timed first, while
nothing else runs, and again after the loops (the drift of a shared machine). Goal: the
loop loses < 10% to input and logging. Also printed: the input alone and the step's CPU time
(on a CPU-only host both share the cores, which bounds the uncached loop).

  python bench/train.py                      # demo sizes on the cached synthetic dataset
  python bench/train.py --config=configs/womd_wayformer.py:baseline --steps=60
  python bench/train.py --config.demo.batch_size=32

Numbers on a shared machine are noisy; the table names the machine.
"""

from __future__ import annotations

import glob
import os
import platform
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(_REPO, "configs", "womd_wayformer.py"), "Config (demo sizes used).")
flags.DEFINE_integer("steps", 60, "Measured steps of the full loop (after warm-up).")
flags.DEFINE_integer("log_every", 10, "Logging interval of the loop (its rate samples).")
FLAGS = flags.FLAGS


def _loop_rates(logdir: str) -> list[float]:
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  rates = []
  for path in sorted(glob.glob(os.path.join(logdir, "events.out.tfevents.*"))):
    for event in tf.compat.v1.train.summary_iterator(path):
      for value in event.summary.value:
        if value.tag == "train/examples_per_sec":
          rates.append((event.step, float(tf.make_ndarray(value.tensor))))
  return [r for _, r in sorted(rates)]


def main(argv):
  del argv
  from pnf_jax import host_memory  # pylint: disable=g-import-not-at-top
  host_memory.retain_freed_memory_on_cpu()  # as `python -m pnf_jax.main` does, before JAX starts
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from pnf_jax import demo, parallel, train  # pylint: disable=g-import-not-at-top

  base = _CONFIG.value
  train_glob, eval_glob = demo.ensure_dataset(base)
  sidecars = demo.ensure_sidecars(base, train_glob, eval_glob) if base.model.pnf.enabled else ""
  config = demo.run_config(base, train_glob, eval_glob, sidecars, base.model.pnf.enabled)
  warmup = FLAGS.log_every
  config.train.num_steps = warmup + FLAGS.steps
  config.train.log_every_steps = FLAGS.log_every
  config.train.eval_every_steps = config.train.num_steps
  config.eval.max_batches = 1
  config.checkpoint.every_steps = config.train.num_steps
  config.logging.progress_bar = False

  # First, with nothing else running: the input alone, uncached (wall and CPU time of all of
  # this process's threads per batch, after a warm-up), then the model-only step on its last
  # batch. (Timed after the loops, the step read 196 ms, against 133 ms in a fresh process, on
  # the 2-core AMD EPYC of 2026-12-20.)
  config.data.cache_examples = False
  run = train.setup_run(config)
  batches = train.train_batches(run, 0)
  for _ in range(3):
    next(batches)
  n_input = max(FLAGS.steps // 2, 10)
  wall, cpu = time.perf_counter(), time.process_time()
  for _ in range(n_input):
    next(batches)
  input_wall = (time.perf_counter() - wall) / n_input
  input_cpu = (time.process_time() - cpu) / n_input
  host_batch = next(batches)  # the model-only step's batch
  batches.close()

  # Model-only: the same jitted step, from the state the loop starts from (its intention
  # points), on one batch resident on the devices.
  step = train.jit_train_step(run)
  batch = parallel.to_global(host_batch, parallel.batch_sharded(run.mesh))
  points = train.fit_intention_points(run)

  def model_only() -> tuple[float, float]:
    """(examples/s from the median step, CPU seconds per step) over FLAGS.steps // 2 steps."""
    leaves = jax.tree.leaves(run.create_state(points))
    leaves, metrics = step(leaves, batch)
    jax.block_until_ready(metrics)
    times = []
    cpu = time.process_time()
    for _ in range(max(FLAGS.steps // 2, 5)):
      t = time.perf_counter()
      leaves, metrics = step(leaves, batch)
      jax.block_until_ready(metrics)
      times.append(time.perf_counter() - t)
    return (config.data.batch_size / float(np.median(times)),
            (time.process_time() - cpu) / len(times))

  step_rate, step_cpu = model_only()

  # Full loop, with and without the cache of transformed scenarios.
  loop = {}
  for cached in (True, False):
    config.data.cache_examples = cached
    with tempfile.TemporaryDirectory() as workdir:
      train.train_and_evaluate(config, workdir)
      rates = _loop_rates(os.path.join(workdir, "tensorboard"))[1:]  # drop the compile interval
    loop[cached] = float(np.median(rates))
  # Once more after the loops: on a shared host the machine's speed drifts within minutes
  # (the same step read 84 to 120 ms in one process on the 2-core AMD EPYC, 2026-12-20).
  step_rate_after, _ = model_only()

  print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{jax.device_count()} {jax.devices()[0].platform} device(s); "
        f"model {'+PnF' if config.model.pnf.enabled else 'baseline'}, "
        f"batch {config.data.batch_size}, {config.train.num_steps} steps")
  print(f"{'measure':<44}{'examples/s':>12}{'ms/step':>10}{'/ step':>8}")
  rows = (("model-only train step", step_rate),
          ("full loop, cached scenarios (the demo)", loop[True]),
          ("full loop, read+parse+transform each batch", loop[False]),
          ("model-only train step, after the loops", step_rate_after))
  for name, rate in rows:
    print(f"{name:<44}{rate:>12.1f}{1000 * config.data.batch_size / rate:>10.1f}"
          f"{rate / step_rate:>8.3f}")
  print("goal: full loop / step >= 0.90")
  # Where the step runs on the host's CPU, the uncached loop needs the step's CPU time and the
  # input's on the same cores: it cannot beat their sum over the cores.
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  step_wall = config.data.batch_size / step_rate
  bound = max(step_wall, (step_cpu + input_cpu) / cores)
  print(f"\ninput alone (read+parse+transform, uncached): {1000 * input_wall:.1f} ms/batch wall, "
        f"{1000 * input_cpu:.1f} ms CPU; train step: {1000 * step_cpu:.1f} ms CPU per step")
  if jax.devices()[0].platform == "cpu":
    print(f"on {cores} cores the uncached loop takes at least {1000 * bound:.1f} ms/step "
          f"(/ step <= {step_wall / bound:.3f})")


if __name__ == "__main__":
  app.run(main)
