"""MotionLM's speed and its tokens' precision, beside Wayformer on the same encoder.

  python bench/motionlm.py                                   # the demo's sizes
  python bench/motionlm.py --config=configs/womd_motionlm.py --batch_size=4

Prints one table:
  - rollouts per second of `forecast` (sampling + detokenising + aggregation) at the config's
    rollout count, with the KV cache and without it (each step reruns the sequence), and the
    cache's speed-up; the two give the same tokens (tests/models/test_motionlm.py);
  - the train step (forward, loss, backward, AdamW) of MotionLM and of the Wayformer of the
    same config variant (configs/womd_wayformer.py), scenarios per second;
  - the motion tokens' quantisation error (metres): every agent valid at the current step, in
    its own frame, ground truth -> greedy tokens -> positions, at the token steps and at every
    record step (with the interpolation between tokens), mean and 99th percentile, on the real
    WOMD record in ../shared/fixtures/womd (when present) and on the synthetic demo's
    validation split (generated if not cached).
Inputs of the speed rows are random arrays of the run's layout (`random_batch`), not data.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time

sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repo root

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from pnf_jax.train import host_memory  # noqa: E402  (imports no JAX)

_RETAINED = host_memory.retain_freed_memory_on_cpu()

import jax  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from pnf_jax import config_args  # noqa: E402
from pnf_jax.data import pipeline  # noqa: E402
from pnf_jax.data.batch import random_batch  # noqa: E402
from pnf_jax.mllm import vocab  # noqa: E402
from pnf_jax.models import factory  # noqa: E402
from pnf_jax.models.motion_tokens import MotionTokenizer  # noqa: E402
from pnf_jax.train import demo  # noqa: E402
from pnf_jax.train import step as step_lib  # noqa: E402
from pnf_jax.train import train  # noqa: E402

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(_REPO, "configs", "womd_motionlm.py") + ":demo",
    "MotionLM experiment config (its sizes and rollout count).")
_BATCH = flags.DEFINE_integer("batch_size", 0, "Scenarios per timed call; 0: data.batch_size.")
_STEPS = flags.DEFINE_integer("steps", 5, "Timed repetitions per row (median).")
_SHARED = flags.DEFINE_string("shared", os.path.join(_REPO, "..", "shared"),
                              "The shared folder with fixtures/womd (skipped when absent).")
_QUANT_RECORDS = flags.DEFINE_integer("quantisation_batches", 10,
                                      "Synthetic validation batches for the quantisation rows.")


def _copy(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(config.to_dict())


def _median_seconds(fn, steps: int) -> float:
  jax.block_until_ready(fn())  # compile and warm up
  times = []
  for _ in range(steps):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


def _model(config, layout):
  model = factory.create_model(config.model, layout, rngs=nnx.Rngs(0),
                               pnf_column_masks=vocab.column_masks(config.model.pnf.groups))
  return nnx.split(model, nnx.Param, ...)


def _rollout_seconds(config, layout, batch, kv_cache: bool) -> float:
  config = _copy(config)
  config.model.motionlm.kv_cache = kv_cache
  graphdef, params, rest = _model(config, layout)
  forecast = jax.jit(lambda p, b: nnx.merge(graphdef, p, rest).forecast(b).gmm)
  return _median_seconds(lambda: forecast(params, batch), _STEPS.value)


def _train_seconds(config, layout, batch) -> float:
  graphdef, params, rest = _model(config, layout)
  tx, schedule = step_lib.make_optimizer(config.train)
  model = nnx.merge(graphdef, params, rest)
  graphdef, state = step_lib.init_train_state(model, tx, use_ema=False)
  step = jax.jit(step_lib.make_train_step(graphdef, tx, schedule,
                                          factory.loss_fn(config.model)))
  holder = {"state": state}

  def run():
    holder["state"], metrics = step(holder["state"], batch)
    return metrics["loss"]

  return _median_seconds(run, _STEPS.value)


def _quantisation(tokenizer, batches, timing) -> tuple[str, ...]:
  """(token-step mean, p99, all-step mean, p99, agents) over every agent of the batches' tracks
  valid at the current step, each in its own frame (origin and heading now), as a target."""
  at_tokens, at_steps, agents = [], [], 0
  now, steps = timing.current_index, tokenizer.token_step_indices()
  for batch in batches:
    tracks = np.asarray(batch.tracks.trajectory, np.float64)  # [B,N,G,7]
    valid = np.asarray(batch.tracks.valid)
    keep = valid[:, :, now]
    track, ok = tracks[keep], valid[keep]  # [K,G,7], [K,G]
    heading = track[:, now, 4]
    rotation = np.stack([np.stack([np.cos(heading), np.sin(heading)], -1),
                         np.stack([-np.sin(heading), np.cos(heading)], -1)], -2)  # [K,2,2]
    frame = lambda xy: np.einsum("kij,k...j->k...i", rotation, xy)  # noqa: E731
    future = frame(track[:, now + 1:, :2] - track[:, now, None, :2]).astype(np.float32)
    velocity = frame(track[:, now, 5:7]).astype(np.float32)
    start = np.zeros_like(velocity)
    future_ok = ok[:, now + 1:]
    tokens, _ = tokenizer.tokenize(future, future_ok, start, velocity)
    back = np.asarray(tokenizer.detokenize(tokens, start, velocity))
    path = np.asarray(tokenizer.upsample(back, start))
    at_tokens.append(np.linalg.norm(back - future[:, steps], axis=-1)[future_ok[:, steps]])
    at_steps.append(np.linalg.norm(path - future, axis=-1)[future_ok])
    agents += int(keep.sum())
  tok, allsteps = np.concatenate(at_tokens), np.concatenate(at_steps)
  return (f"{tok.mean():.3f}", f"{np.percentile(tok, 99):.3f}", f"{allsteps.mean():.3f}",
          f"{np.percentile(allsteps, 99):.3f}", str(agents))


def main(argv):
  del argv
  config = _CONFIG.value
  if config.model.name != "motionlm":
    raise app.UsageError("--config must be a MotionLM config (configs/womd_motionlm.py)")
  layout = train.batch_layout(config)
  b = _BATCH.value or config.data.batch_size
  batch = jax.device_put(random_batch(layout, b, seed=0))
  m = config.model.motionlm
  examples = b * layout.num_targets
  rollouts = examples * m.num_rollouts
  cached = _rollout_seconds(config, layout, batch, True)
  uncached = _rollout_seconds(config, layout, batch, False)

  # The Wayformer of the same variant, with this run's data and PnF settings.
  wayformer = config_args.sibling_config(os.path.join(_REPO, "configs", "womd_motionlm.py"),
                                         "womd_wayformer.py").get_config(_variant_arg())
  wayformer.data = config.data
  wayformer.model.pnf = config.model.pnf
  mlm_train = _train_seconds(config, layout, batch)
  wf_train = _train_seconds(wayformer, layout, batch)

  print(f"\nbench/motionlm.py --config={_config_arg()}  (batch {b} scenarios x "
        f"{layout.num_targets} targets = {examples} examples; {m.num_rollouts} rollouts each; "
        f"{m.num_layers} decoder layers, d_model {config.model.d_model})")
  print(f"machine: {platform.processor() or platform.machine()}, os.cpu_count()="
        f"{os.cpu_count()}, backend {jax.default_backend()}, load average "
        f"{os.getloadavg()[0]:.2f}; median of {_STEPS.value} after warm-up")
  header = f"{'row':<44} {'seconds':>9} {'per second':>14}"
  print(header + "\n" + "-" * len(header))
  print(f"{'forecast, KV cache (rollouts/s)':<44} {cached:>9.4f} {rollouts / cached:>14,.0f}")
  print(f"{'forecast, no cache (rollouts/s)':<44} {uncached:>9.4f} {rollouts / uncached:>14,.0f}")
  print(f"{'  the cache speeds rollouts up':<44} {'':>9} {uncached / cached:>13.2f}x")
  print(f"{'train step, MotionLM (scenarios/s)':<44} {mlm_train:>9.4f} {b / mlm_train:>14,.1f}")
  print(f"{'train step, Wayformer (scenarios/s)':<44} {wf_train:>9.4f} {b / wf_train:>14,.1f}")
  print(f"{'  MotionLM step / Wayformer step':<44} {'':>9} {mlm_train / wf_train:>13.2f}x")

  tokenizer = MotionTokenizer.for_layout(m.num_bins, m.max_delta_m, m.token_interval_s,
                                        layout.timing.step_seconds, layout.num_future)
  print(f"\nquantisation error (metres) of the {tokenizer.num_bins} x {tokenizer.num_bins} grid,"
        f" +-{tokenizer.max_delta_m} m per {tokenizer.interval_s} s step "
        f"({tokenizer.bin_m:.3f} m bins)")
  header = (f"{'data':<34} {'tokens mean':>11} {'p99':>7} {'all steps mean':>14} {'p99':>7} "
            f"{'agents':>8}")
  print(header + "\n" + "-" * len(header))
  fixture = os.path.join(_SHARED.value, "fixtures", "womd", "motion_data_one_example.tfrecord")
  if os.path.exists(fixture):
    c = _copy(config.data)
    c.num_roadgraph_samples = 20000
    rows = _quantisation(tokenizer, pipeline.iterate_batches(fixture, c, layout, training=False,
                                                             seed=0), layout.timing)
    print(f"{'real WOMD (shared fixture)':<34} " + _row(rows))
  else:
    print(f"{'real WOMD (shared fixture)':<34} absent: {fixture}")
  splits = demo.ensure_dataset(config)
  c = _copy(config.data)
  c.num_roadgraph_samples = config.demo.synthetic.num_roadgraph_samples
  batches = pipeline.iterate_batches(splits.validation, c, layout, training=False, seed=0)
  rows = _quantisation(tokenizer, (batch for _, batch in zip(range(_QUANT_RECORDS.value),
                                                            batches)), layout.timing)
  print(f"{'SYNTHETIC demo validation split':<34} " + _row(rows))
  print(f"(retained heap: {_RETAINED})")


def _row(values) -> str:
  tok_mean, tok_p99, all_mean, all_p99, targets = values
  return f"{tok_mean:>11} {tok_p99:>7} {all_mean:>14} {all_p99:>7} {targets:>8}"


def _config_arg() -> str:
  """The --config flag as given, its path relative to the repository (the default's when
  absent)."""
  for arg in sys.argv[1:]:
    if arg.startswith("--config="):
      path, colon, variant = arg[len("--config="):].partition(":")
      return os.path.relpath(path, _REPO) + colon + variant
  return "configs/womd_motionlm.py:demo"


def _variant_arg() -> str:
  return _config_arg().partition(":")[2]


if __name__ == "__main__":
  app.run(main)
