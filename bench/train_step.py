"""Train-step and inference speed of a model preset on random batches of its layout.

  python bench/train_step.py --preset=unitraj_parity            # UniTraj's shapes, fp32
  python bench/train_step.py --preset=paper --batch_sizes=4 --steps=10
  python bench/train_step.py --preset=unitraj_parity \
      --reference_name=UniTraj --reference_seconds=train4=1.83,train16=6.63,forward1=0.0885

Prints one table: train step (forward, loss, backward, AdamW update; median of --steps after
warm-up) at each training batch size, inference latency (forward; forward + aggregation to 6
modes) at each inference batch size, compile times, peak RSS, the FLOPs XLA counts for each
compiled step, the achieved FLOP/s and the fraction of a matrix-product peak measured in the
same run (a step cannot beat FLOPs / peak), and the machine's load average (other users' work
slows every row; on a shared machine compare rows of one run, or CPU seconds). Inputs are
random arrays (`random_batch`), not data. Runs on whatever backend JAX picks (CPU or GPU).
With --reference_seconds (another implementation timed beside it on the same machine) it adds
the speed-ups and the GFLOP/s that a 2x speed-up on the same work would need.
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import sys
import time

from absl import app, flags

from pnf_jax.train import host_memory  # imports no JAX

# The heap policy of `python -m pnf_jax.main` (pnf_jax/train/host_memory.py) must be set before JAX
# starts its threads, so before the flags are parsed; --noretain_heap measures without it.
_RETAINED = "--noretain_heap" not in sys.argv[1:] and host_memory.retain_freed_memory_on_cpu()

import jax  # pylint: disable=g-import-not-at-top,wrong-import-position
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pnf_jax.data.batch import random_batch
from pnf_jax.mllm import vocab
from pnf_jax.models import cpu_kernels, presets
from pnf_jax.models.aggregation import aggregate_modes
from pnf_jax.models.factory import create_model
from pnf_jax.models.loss import compute_loss
from pnf_jax.models.summary import preset_layout

_PRESET = flags.DEFINE_enum("preset", "unitraj_parity", presets.PRESETS, "Model preset.")
_TRAIN_BATCHES = flags.DEFINE_list("batch_sizes", ["4", "16"], "Training batch sizes.")
_INFER_BATCHES = flags.DEFINE_list("inference_batch_sizes", ["1", "16"], "Inference batch sizes.")
_STEPS = flags.DEFINE_integer("steps", 10, "Timed repetitions per measurement (median).")
_REFERENCE = flags.DEFINE_list(
    "reference_seconds", [],
    "Another implementation's wall seconds on the same shapes and machine, measured beside this "
    "run, as ROW=SECONDS with ROW one of train<B>, forward<B> (e.g. train4=1.83,forward1=0.088): "
    "prints the speed-up and the GFLOP/s a 2x speed-up would need against the matmul peak.")
_REFERENCE_NAME = flags.DEFINE_string("reference_name", "reference",
                                      "Name of the --reference_seconds implementation.")
_DTYPE = flags.DEFINE_enum("compute_dtype", "float32", ["float32", "bfloat16"],
                           "Precision of params and inputs inside the step.")
_REMAT = flags.DEFINE_bool("remat", None, "Override the preset's model.remat.")
_CPU_KERNELS = flags.DEFINE_enum("cpu_kernels", None, list(cpu_kernels.SETTINGS),
                                 "Override model.cpu_kernels (pnf_jax/models/cpu_kernels.py).")
flags.DEFINE_bool(
    "retain_heap", True,
    "Where no GPU/TPU plugin is installed: keep freed memory in the process heap (as the main "
    "does; read from sys.argv before JAX starts, see _RETAINED).")


def _cast(tree, dtype):
  return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                      tree)


def _compile(fn, *args):
  """(compiled, seconds to lower + compile, flops XLA counts or nan)."""
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  seconds = time.perf_counter() - start
  try:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))
  except Exception:  # pylint: disable=broad-except
    flops = float("nan")
  return compiled, seconds, flops


def _flops_without_query_chunks(fn, *args) -> float:
  """FLOPs of fn with the attention's query chunks off (`pnf_jax.models.cpu_kernels.QUERY_CHUNK`).

  XLA's cost analysis counts a while loop's body once, so the chunked program would be
  credited with a fraction of its attention products; the unchunked program does the same
  products in one pass (the chunked backward recomputes the logits once more, not counted) and
  is counted in full. It is only lowered here, never timed.
  """
  saved = cpu_kernels.QUERY_CHUNK
  cpu_kernels.QUERY_CHUNK = 1 << 30  # no query count is a multiple of this: one pass
  try:
    # A new function object: jax.jit would otherwise reuse the trace made with the chunks.
    cost = jax.jit(lambda *a: fn(*a)).lower(*args).cost_analysis()
  finally:
    cpu_kernels.QUERY_CHUNK = saved
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", float("nan")))


def _median_seconds(fn, steps):
  """(median wall seconds, median process CPU seconds) per call, after one warm-up call.

  CPU time (all threads) is reported too because the wall time of a shared machine moves with
  other users' load; on an idle machine wall ~= CPU / cores used.
  """
  jax.block_until_ready(fn())  # warm-up
  walls, cpus = [], []
  for _ in range(steps):
    start, cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    walls.append(time.perf_counter() - start)
    cpus.append(time.process_time() - cpu)
  return statistics.median(walls), statistics.median(cpus)


def _matmul_peak(m, k, n, dtype, reps):
  """(GFLOP/s per wall second, GFLOP/s per CPU second) of an (m,k)x(k,n) product, best of reps."""
  a = jnp.asarray(np.random.default_rng(0).normal(size=(m, k)), dtype)
  b = jnp.asarray(np.random.default_rng(1).normal(size=(k, n)), dtype)
  f = jax.jit(jnp.dot)
  jax.block_until_ready(f(a, b))
  best_wall = best_cpu = float("inf")
  for _ in range(reps):
    start, cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(f(a, b))
    best_wall = min(best_wall, time.perf_counter() - start)
    best_cpu = min(best_cpu, time.process_time() - cpu)
  flop = 2.0 * m * k * n / 1e9
  return flop / best_wall, flop / max(best_cpu, 1e-9)


def _peak_memory() -> str:
  rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
  text = f"{rss:,.0f} MiB host RSS"
  stats = jax.devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats and jax.default_backend() != "cpu":
    text += f", {stats['peak_bytes_in_use'] / 2**20:,.0f} MiB device peak"
  return text


def main(argv):
  del argv
  retained = _RETAINED
  reference = _reference_seconds()  # a typo fails now, not after the measurements
  load_before = os.getloadavg()
  preset = _PRESET.value
  config = presets.get_model_config(preset)
  if _REMAT.value is not None:
    config.remat = _REMAT.value
  if _CPU_KERNELS.value is not None:
    config.cpu_kernels = _CPU_KERNELS.value
  layout = preset_layout(preset, vocab.multihot_dims(config.pnf.enabled))
  dtype = jnp.bfloat16 if _DTYPE.value == "bfloat16" else jnp.float32
  model = create_model(config, layout, rngs=nnx.Rngs(0),
                       pnf_column_masks=vocab.column_masks(config.pnf.groups))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  num_params = sum(x.size for x in jax.tree.leaves(params))
  tx = optax.adamw(1e-4)
  opt_state = tx.init(params)

  def train_step(params, rest, opt_state, batch):
    def objective(p):
      # copy=True: fresh Variables in this trace, so dropout may advance its RNG counter.
      m = nnx.merge(graphdef, _cast(p, dtype), rest, copy=True)
      pred = _cast(m(_cast(batch, dtype), deterministic=False), jnp.float32)
      loss, _ = compute_loss(pred, batch, config.loss)
      return loss, nnx.state(m, nnx.Not(nnx.Param))
    (loss, rest), grads = jax.value_and_grad(objective, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), rest, opt_state, loss

  def forward(params, rest, batch):
    m = nnx.merge(graphdef, _cast(params, dtype), rest)
    return _cast(m(_cast(batch, dtype), deterministic=True), jnp.float32)

  def infer(params, rest, batch):
    return aggregate_modes(forward(params, rest, batch), config.aggregation)

  big = 4096 if jax.default_backend() == "cpu" else 8192
  peak, peak_cpu = _matmul_peak(big, big, big, dtype, 3)
  tokens = (layout.num_agents * layout.num_history
            + layout.num_polylines * layout.points_per_polyline
            + (layout.num_history * layout.num_traffic_lights if config.encoder.use_traffic_lights
               else 0))
  skinny, _ = _matmul_peak(4 * tokens, config.d_model, 2 * config.d_model, dtype, 5)

  rows = []
  for bs in (int(b) for b in _TRAIN_BATCHES.value):
    batch = jax.device_put(random_batch(layout, bs, seed=bs))
    compiled, compile_s, _ = _compile(train_step, params, rest, opt_state, batch)
    flops = _flops_without_query_chunks(train_step, params, rest, opt_state, batch)
    state = [params, rest, opt_state]

    def run():
      state[0], state[1], state[2], loss = compiled(*state, batch)
      return loss

    loss = float(run())
    if not np.isfinite(loss):
      raise FloatingPointError(f"non-finite loss {loss} at batch {bs}")
    rows.append((f"train step, batch {bs}", _median_seconds(run, _STEPS.value), compile_s, flops,
                 f"train{bs}"))
  for bs in (int(b) for b in _INFER_BATCHES.value):
    batch = jax.device_put(random_batch(layout, bs, seed=100 + bs))
    for name, fn in (("forward", forward), ("forward + aggregation", infer)):
      compiled, compile_s, _ = _compile(fn, params, rest, batch)
      flops = _flops_without_query_chunks(fn, params, rest, batch)
      rows.append((f"{name}, batch {bs}", _median_seconds(lambda: compiled(params, rest, batch),
                                                         _STEPS.value), compile_s, flops,
                   f"forward{bs}" if fn is forward else ""))

  load_after = os.getloadavg()
  device = jax.devices()[0]
  print(f"\nbench/train_step.py --preset={preset}  ({num_params:,} params, {_DTYPE.value}, "
        f"remat={config.remat}, cpu_kernels={config.cpu_kernels} "
        f"({'on' if cpu_kernels.enabled(config.cpu_kernels) else 'off'}), "
        f"retain_heap={retained}, random inputs: {tokens:,} encoder "
        f"tokens/example, "
        f"{layout.num_targets} target(s)/scenario, {layout.num_future} future steps)")
  print(f"machine: {platform.processor() or platform.machine()}, os.cpu_count()={os.cpu_count()}, "
        f"jax {jax.__version__} on {device.platform}: {device.device_kind}; load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (1 min)")
  again = _matmul_peak(big, big, big, dtype, 3)  # again after the timings: best of both
  peak, peak_cpu = max(peak, again[0]), max(peak_cpu, again[1])
  on_cpu = jax.default_backend() == "cpu"
  print(f"matmul peak measured now ({_DTYPE.value}): {peak:,.0f} GFLOP/s at {big}^3"
        + (f" ({peak_cpu:,.0f} per CPU-second)" if on_cpu else "")
        + f"; {skinny:,.0f} GFLOP/s on the skinny {4 * tokens}x{config.d_model}x"
        f"{2 * config.d_model} K/V-projection shape")
  if on_cpu:
    print("% peak = (FLOPs / CPU seconds) / (matmul FLOPs / CPU seconds): utilisation of the CPU "
          "time the step got, robust to other users' load; GFLOP/s is per wall second.")
  header = (f"{'measurement':<30} {'median s':>10} {'cpu s':>8} {'compile s':>10} {'GFLOP':>9} "
            f"{'GFLOP/s':>9} {'% peak':>7}")
  print(header)
  print("-" * len(header))
  for name, (seconds, cpu_s), compile_s, flops, _ in rows:
    rate = flops / seconds / 1e9
    use = (flops / cpu_s / 1e9 / peak_cpu) if on_cpu else rate / peak
    print(f"{name:<30} {seconds:>10.4f} {cpu_s:>8.3f} {compile_s:>10.1f} {flops / 1e9:>9.1f} "
          f"{rate:>9.1f} {100 * use:>6.1f}%")
  print(f"peak memory: {_peak_memory()}; steps timed per row: {_STEPS.value} (median)")
  if reference:
    _print_reference(rows, peak, reference)


def _reference_seconds() -> dict[str, float]:
  """--reference_seconds as {row key: seconds}; checked before anything is measured."""
  known = ({f"train{b}" for b in _TRAIN_BATCHES.value}
           | {f"forward{b}" for b in _INFER_BATCHES.value})
  reference = {}
  for item in _REFERENCE.value:
    key, _, value = item.partition("=")
    if key.strip() not in known:
      raise app.UsageError(f"--reference_seconds: {key.strip()!r} is not a row of this run "
                           f"(rows: {sorted(known)})")
    reference[key.strip()] = float(value)
  return reference


def _print_reference(rows, peak: float, reference: dict[str, float]) -> None:
  """Speed-ups against --reference_seconds, and what 2x would take on this machine."""
  name = _REFERENCE_NAME.value
  print(f"\nagainst {name} (its seconds as given; same shapes, measured beside this run). A step "
        "doing the same FLOPs 2x faster than it needs FLOPs / (its seconds / 2):")
  header = (f"{'measurement':<30} {name + ' s':>12} {'this s':>8} {'speed-up':>9} "
            f"{'2x needs GFLOP/s':>17} {'= % of peak':>12}")
  print(header)
  print("-" * len(header))
  for label, (seconds, _), _, flops, key in rows:
    if key in reference:
      theirs = reference[key]
      needed = flops / (theirs / 2) / 1e9
      print(f"{label:<30} {theirs:>12.4f} {seconds:>8.4f} {theirs / seconds:>8.2f}x "
            f"{needed:>17.1f} {100 * needed / peak:>11.1f}%")
  print(f"(% of peak: of the {peak:,.0f} GFLOP/s wall-clock matmul peak measured in this run)")


if __name__ == "__main__":
  app.run(main)
