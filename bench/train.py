r"""Benchmark: examples/s of the full training loop against the model-only train step.

The full loop is `train.train_and_evaluate` itself (tf.data input, device prefetch, jitted
step, logging, checkpoints), measured from its own `train/examples_per_sec` TensorBoard
scalars after the first (compiling) interval, three times: with the demo's in-memory cache of
transformed scenarios (`data.cache_examples`, what the demo runs), from the raw shards (every
batch read, parsed and transformed), and from preprocessed shards (`data.preprocessed_dir`:
transformed once into files, built before the loop, then read). The model-only figure times
the same jitted step on one batch already on the devices, from the loop's initial state,
before and after each loop, and each loop is set against the mean of the two (the drift of a
shared machine). Goal: the loop loses < 10% to input and logging. Also printed: the input
alone and the step's CPU time (on a CPU-only host both share the cores, which bounds the loop).

  python bench/train.py                      # the demo's sizes on its synthetic dataset
  python bench/train.py --config=configs/womd_wayformer.py:demo,baseline --steps=60
  python bench/train.py --config.data.batch_size=32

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
    "config", os.path.join(_REPO, "configs", "womd_wayformer.py:demo"),
    "Config: its sizes, on the demo's synthetic dataset.")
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
  from pnf_jax.train import host_memory  # pylint: disable=g-import-not-at-top
  host_memory.retain_freed_memory_on_cpu()  # as `python -m pnf_jax.main` does, before JAX starts
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import demo, parallel, sidecars, train  # pylint: disable=g-import-not-at-top

  base = _CONFIG.value
  splits = demo.ensure_dataset(base)
  sidecars = sidecars.ensure_sidecars(base, splits) if base.model.pnf.enabled else ""
  config = demo.run_config(base, splits.train, splits.validation, sidecars,
                           base.model.pnf.enabled)
  warmup = FLAGS.log_every
  config.train.num_steps = warmup + FLAGS.steps
  config.train.log_every_steps = FLAGS.log_every
  config.train.eval_every_steps = config.train.num_steps
  config.eval.max_batches = 1
  config.checkpoint.every_steps = config.train.num_steps
  config.logging.progress_bar = False

  # First, with nothing else running: the input alone (wall and CPU time of all of this
  # process's threads per batch, after a warm-up), from the raw shards, then from preprocessed
  # ones (built here, and read again by the preprocessed loop below).
  config.data.cache_examples = False
  run = train.setup_run(config)
  preprocessed_dir = tempfile.TemporaryDirectory()

  def input_alone(preprocessed: bool):
    """(wall s, CPU s) per batch of the input with no in-memory cache, and its last batch."""
    run.config.data.preprocessed_dir = preprocessed_dir.name if preprocessed else ""
    batches = train.train_batches(run, 0)  # builds the preprocessed files first
    for _ in range(3):
      next(batches)
    n_input = max(FLAGS.steps // 2, 10)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(n_input):
      next(batches)
    result = ((time.perf_counter() - wall) / n_input, (time.process_time() - cpu) / n_input,
              next(batches))
    batches.close()
    return result

  input_wall, input_cpu, host_batch = input_alone(False)  # host_batch: the model-only step's
  pre_wall, pre_cpu, _ = input_alone(True)
  run.config.data.preprocessed_dir = ""

  # Model-only: the same jitted step, from the state the loop starts from (its intention
  # points), on one batch resident on the devices.
  step = train.jit_train_step(run)
  batch = parallel.to_global(host_batch, parallel.batch_sharded(run.mesh))
  points = train.fit_intention_points(run)

  def model_only() -> tuple[float, float]:
    """(examples/s, CPU seconds per step) measured as the loop's own rate is: the median over
    intervals of FLAGS.log_every steps dispatched back to back and waited for at the end (the
    loop reads its metrics there), FLAGS.steps in all."""
    leaves = jax.tree.leaves(run.create_state(points))
    leaves, metrics = step(leaves, batch)
    jax.block_until_ready(metrics)
    rates, cpu = [], time.process_time()
    for _ in range(max(FLAGS.steps // FLAGS.log_every, 1)):
      wall = time.perf_counter()
      for _ in range(FLAGS.log_every):
        leaves, metrics = step(leaves, batch)
      jax.block_until_ready(metrics)
      rates.append(config.data.batch_size * FLAGS.log_every / (time.perf_counter() - wall))
    return (float(np.median(rates)),
            (time.process_time() - cpu) / (len(rates) * FLAGS.log_every))

  # The full loop from each source, with the model-only step timed before and after each: on
  # a shared host the machine's speed drifts within minutes, so each loop is set against the
  # mean of the two model-only figures beside it.
  step_rates, step_cpus, loop = [], [], {}
  rate, cpu = model_only()
  step_rates.append(rate)
  step_cpus.append(cpu)
  for source in ("cached", "raw", "preprocessed"):
    config.data.cache_examples = source == "cached"
    config.data.preprocessed_dir = preprocessed_dir.name if source == "preprocessed" else ""
    with tempfile.TemporaryDirectory() as workdir:
      train.train_and_evaluate(config, workdir)
      rates = _loop_rates(os.path.join(workdir, "tensorboard"))[1:]  # drop the compile interval
    loop[source] = float(np.median(rates))
    rate, cpu = model_only()
    step_rates.append(rate)
    step_cpus.append(cpu)
  preprocessed_dir.cleanup()

  print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{jax.device_count()} {jax.devices()[0].platform} device(s); "
        f"model {'+PnF' if config.model.pnf.enabled else 'baseline'}, "
        f"batch {config.data.batch_size}, {config.train.num_steps} steps")
  print(f"{'full loop, input from':<34}{'examples/s':>11}{'ms/step':>9}"
        f"{'step before / after':>22}{'/ step':>8}")
  names = {"cached": "scenarios cached in memory (demo)", "raw": "raw shards (read+parse+transf.)",
           "preprocessed": "preprocessed shards"}
  ratios = []
  for k, source in enumerate(("cached", "raw", "preprocessed")):
    before, after = step_rates[k], step_rates[k + 1]
    ratios.append(loop[source] / ((before + after) / 2))
    print(f"{names[source]:<34}{loop[source]:>11.1f}{1000 * config.data.batch_size / loop[source]:>9.1f}"
          f"{f'{before:.1f} / {after:.1f}':>22}{ratios[-1]:>8.3f}")
  print("(step before / after: the model-only step's examples/s; goal: full loop / step >= 0.90)")
  step_rate, step_cpu = float(np.mean(step_rates)), float(np.mean(step_cpus))
  # Where the step runs on the host's CPU, the uncached loop needs the step's CPU time and the
  # input's on the same cores: it cannot beat their sum over the cores.
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  step_wall = config.data.batch_size / step_rate
  print(f"\ninput alone, per batch: raw shards {1000 * input_wall:.1f} ms wall, "
        f"{1000 * input_cpu:.1f} ms CPU; preprocessed shards {1000 * pre_wall:.1f} ms wall, "
        f"{1000 * pre_cpu:.1f} ms CPU; train step: {1000 * step_cpu:.1f} ms CPU per step")
  if jax.devices()[0].platform == "cpu":
    for name, cpu in (("raw", input_cpu), ("preprocessed", pre_cpu)):
      bound = max(step_wall, (step_cpu + cpu) / cores)
      print(f"on {cores} cores the loop from {name} shards takes at least {1000 * bound:.1f} "
            f"ms/step (/ step <= {step_wall / bound:.3f})")

if __name__ == "__main__":
  app.run(main)
