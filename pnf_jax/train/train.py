"""Training and evaluation: `train_and_evaluate(config, workdir)`, `evaluate`, `predict`.

Reads top to bottom:
  1. the run's set-up (mesh, batch layout, model, optimizer) from the config;
  2. the data streams (this process's share of the files);
  3. evaluation over a split: the official-compatible WOMD metrics;
  4. the training loop: resume, jitted steps, logging, evaluation, checkpoints, SIGTERM;
  5. `evaluate` and `predict` for a saved checkpoint.

Workdir layout: `config.json`, `checkpoints/<step>/`, `tensorboard/`, `eval/metrics_*.json`,
`predictions/` (see pnf_jax/train/predict.py).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from typing import Any, Iterator, Optional

import jax
import ml_collections
from jax.experimental import multihost_utils
import numpy as np
from flax import nnx

from pnf_jax.train import checkpoint as ckpt_lib
from pnf_jax.train import parallel
from pnf_jax.train import pictures
from pnf_jax.train import predict as predict_lib
from pnf_jax.train import run_files
from pnf_jax.train import scoring
from pnf_jax.train import logs
from pnf_jax.train import nuscenes_scoring
from pnf_jax.train import step as step_lib
from pnf_jax.data import files as files_lib
from pnf_jax.data import pipeline
from pnf_jax.data import records as records_lib
from pnf_jax.data.batch import Batch, BatchLayout
from pnf_jax.data.tfds import reader as tfds_reader
from pnf_jax.eval import stderr as stderr_lib
from pnf_jax.metrics import womd
from pnf_jax.mllm import manifest, vocab
from pnf_jax.models import factory, intention_points


# ----------------------------------------------------------------------------------------------
# 1. Set-up
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Run:
  """What every mode derives from the config before touching data or checkpoints."""
  config: ml_collections.ConfigDict
  mesh: jax.sharding.Mesh
  layout: BatchLayout
  graphdef: nnx.GraphDef
  tx: Any
  schedule: Any
  create_state: Any  # (intention_points=None) -> TrainState at step 0, jitted onto the mesh
  abstract_state: Any  # TrainState of ShapeDtypeStructs with the replicated sharding

  @property
  def uses_mllm(self) -> bool:
    return bool(self.config.model.pnf.enabled)

  def state(self, leaves: list) -> step_lib.TrainState:
    """The TrainState of its leaves (`jax.tree.leaves(state)`, as the train step takes them)."""
    return jax.tree.unflatten(jax.tree.structure(self.abstract_state), leaves)


def use_compilation_cache(directory: str) -> None:
  """Keeps the compiled XLA programs in `directory` (JAX's persistent compilation cache), so a
  run started again (resumed, or the demo's next run) loads them instead of compiling them.

  "" leaves JAX's setting alone, and so does a cache JAX already has (JAX_COMPILATION_CACHE_DIR
  or `jax_compilation_cache_dir`). JAX's CPU loader rejects an entry compiled for another
  machine's CPU (and compiles again).
  """
  if directory and not jax.config.jax_compilation_cache_dir:
    jax.config.update("jax_compilation_cache_dir", os.path.expanduser(directory))


def batch_layout(config: ml_collections.ConfigDict) -> BatchLayout:
  """The run's batch layout: config.data's sizes, and the vocabulary's multi-hot widths when
  PnF is on (the sidecars' columns)."""
  return pipeline.layout_from_config(config.data, vocab.multihot_dims(config.model.pnf.enabled))


def setup_run(config: ml_collections.ConfigDict) -> Run:
  """Builds the mesh, the layout and the model/optimizer constructors (no arrays yet)."""
  use_compilation_cache(config.train.compilation_cache_dir)  # before anything compiles
  factory.check_config(config.model)
  if config.data.get("pack_targets") and config.model.get("motionlm", {}).get("joint_pairs"):
    raise ValueError("data.pack_targets fills a row with the targets of several scenarios and "
                     "motionlm.joint_pairs decodes targets 2p and 2p+1 of one scenario jointly: "
                     "turn one of them off")
  mesh = parallel.make_mesh(config.train.num_devices)
  layout = batch_layout(config)
  tx, schedule = step_lib.make_optimizer(config.train)
  use_ema = config.train.ema_decay > 0

  masks = vocab.column_masks(config.model.pnf.groups)

  def create_state(intention_points=None) -> step_lib.TrainState:
    model = factory.create_model(config.model, layout, rngs=nnx.Rngs(config.train.seed),
                                 intention_points=intention_points, pnf_column_masks=masks)
    return step_lib.init_train_state(model, tx, use_ema)[1]

  # The graph definition is static; take it from an abstract model (no parameters are made).
  abstract_model = nnx.eval_shape(
      lambda: factory.create_model(config.model, layout, rngs=nnx.Rngs(config.train.seed),
                                   pnf_column_masks=masks))
  graphdef = nnx.split(abstract_model, nnx.Param, ...)[0]
  replicated = parallel.replicated(mesh)
  abstract_state = ckpt_lib.with_sharding(jax.eval_shape(create_state), replicated)
  return Run(config=config, mesh=mesh, layout=layout, graphdef=graphdef, tx=tx,
             schedule=schedule, create_state=jax.jit(create_state, out_shardings=replicated),
             abstract_state=abstract_state)


def make_checkpointer(config: ml_collections.ConfigDict, workdir: str) -> ckpt_lib.Checkpointer:
  c = config.checkpoint
  return ckpt_lib.Checkpointer(os.path.join(workdir, "checkpoints"), max_to_keep=c.max_to_keep,
                               best_metric=c.best_metric, best_mode=c.best_mode,
                               async_save=c.async_save)


def jit_train_step(run: Run):
  """The whole optimizer step as one jitted function over the mesh, on the TrainState's leaves:
  `(leaves, batch) -> (leaves, metrics)`, leaves donated (`jax.tree.leaves(state)`; `run.state`
  rebuilds the TrainState). Jitted on the TrainState itself, every call would flatten and
  rebuild its hundreds of nnx Variables in Python, host time each step."""
  step = step_lib.make_train_step(run.graphdef, run.tx, run.schedule,
                                  factory.loss_fn(run.config.model),
                                  ema_decay=run.config.train.ema_decay,
                                  compute_dtype=run.config.train.compute_dtype)

  def leaf_step(leaves, batch):
    state, metrics = step(run.state(leaves), batch)
    return jax.tree.leaves(state), metrics

  replicated = parallel.replicated(run.mesh)
  return jax.jit(leaf_step, out_shardings=(replicated, replicated), donate_argnums=0)


def jit_eval_step(run: Run):
  """Model + mode aggregation as one jitted function: (params, model_state, batch) -> modes."""
  step = step_lib.make_eval_step(run.graphdef, factory.output_modes_fn(run.config.model),
                                 compute_dtype=run.config.train.compute_dtype)
  sharded = parallel.batch_sharded(run.mesh)
  return jax.jit(step, out_shardings=(sharded, sharded))


# ----------------------------------------------------------------------------------------------
# 2. Data
# ----------------------------------------------------------------------------------------------

def _process_data_config(data_config: ml_collections.ConfigDict, mesh) -> ml_collections.ConfigDict:
  """This process's view of config.data: batch sizes divided by the number of processes."""
  local = ml_collections.ConfigDict(data_config.to_dict())
  local.batch_size = parallel.process_local_batch_size(data_config.batch_size, mesh)
  local.eval_batch_size = parallel.process_local_batch_size(data_config.eval_batch_size, mesh)
  return local


def train_batches(run: Run, start_batch: int) -> Iterator[Batch]:
  """The endless shuffled training stream of this process, from batch `start_batch`."""
  c = run.config.data
  return pipeline.iterate_batches(
      c.train_files, _process_data_config(c, run.mesh), run.layout, training=True, seed=c.seed,
      start_batch=start_batch, process_index=jax.process_index(),
      process_count=jax.process_count(), sidecar_dir=_sidecar_dir(run))


def split_files(data_config, files: str) -> list[str]:
  """The files a split's spec reads: its shards, or those of a `tfds:<split>`."""
  split = tfds_reader.split_of(files)
  if split:
    return tfds_reader.split_files(pipeline.tfds_dir(data_config), split)[0]
  return files_lib.list_shards(files)


def eval_batches(run: Run, files: str | None = None) -> Iterator[Batch]:
  """One pass over this process's share of the eval split, or of `files` (last batch padded).

  Every eval step is one computation over all devices, so on several hosts each process must
  yield the same number of batches: give the eval split a shard count that divides evenly.
  """
  c = run.config.data
  batches = pipeline.iterate_batches(
      files or c.eval_files, _process_data_config(c, run.mesh), run.layout, training=False,
      seed=c.seed,
      process_index=jax.process_index(), process_count=jax.process_count(),
      sidecar_dir=_sidecar_dir(run))
  max_batches = run.config.eval.max_batches
  for i, batch in enumerate(batches):
    if 0 <= max_batches <= i:
      return
    yield batch


def fit_intention_points(run: Run) -> Optional[np.ndarray]:
  """The decoder's intention points [C,K,2] from the training split, or None when it has none.

  Every process reads the same files from the start (no shuffle, no cache), so all processes
  fit the same points.
  """
  if not factory.uses_intention_points(run.config.model):
    return None
  d = run.config.model.decoder
  c = _process_data_config(run.config.data, run.mesh)  # a copy
  c.cache_examples = False

  def fit() -> np.ndarray:
    batches = pipeline.iterate_batches(c.train_files, c, run.layout, training=False,
                                       seed=c.seed, sidecar_dir=_sidecar_dir(run))
    points, used = intention_points.fit_from_batches(
        batches, d.num_modes, num_endpoints=d.intention_fit_endpoints,
        seed=run.config.train.seed)
    logging.info("Intention points: k-means of %d final positions, %d per agent type.", used,
                 d.num_modes)
    return points

  if not d.intention_points_cache_dir:
    return fit()
  # Everything the fit reads: the files (path, size, mtime), the target selection and seeds.
  settings = dict(files=[records_lib.file_identity(f) for f in split_files(c, c.train_files)],
                  num_targets=c.num_targets, num_agents=c.num_agents,
                  num_roadgraph_samples=c.num_roadgraph_samples, skip_corrupt=c.skip_corrupt,
                  num_modes=d.num_modes, num_endpoints=d.intention_fit_endpoints,
                  seed=run.config.train.seed)
  points, hit = intention_points.cached(d.intention_points_cache_dir, settings, d.num_modes, fit)
  if hit:
    logging.info("Intention points: reused the fit in %s.", d.intention_points_cache_dir)
  return points


_NO_SIDECARS = (
    "PnF is enabled (config.model.pnf.enabled) but config.data.sidecar_dir is empty: make the "
    "MLLM sidecars (tools/annotate.py) or run the baseline (:baseline)")


def _sidecar_dir(run: Run) -> Optional[str]:
  if not run.uses_mllm:
    return None
  sidecar_dir = run.config.data.sidecar_dir
  if not sidecar_dir:
    if not tfds_reader.raw_split_keys(run.config.data):
      return None  # every split is a TFDS dataset's, its answers inside
    raise ValueError(_NO_SIDECARS)
  made = manifest.read_manifest(sidecar_dir)
  if made is not None:  # sidecars of another vocabulary have other columns
    manifest.check_layout(made)
  return sidecar_dir


# ----------------------------------------------------------------------------------------------
# 3. Evaluation
# ----------------------------------------------------------------------------------------------

def infer(run: Run, eval_step, state: step_lib.TrainState, files: str | None = None
          ) -> Iterator[tuple[Batch, Batch, jax.Array, jax.Array]]:
  """(host batch, device batch, trajectories [B,T,6,F,2], scores [B,T,6]) over the eval split
  (or `files`).

  Trajectories and scores are global (sharded) arrays in the target frame.
  """
  params, model_state = state.eval_params(), state.model_state
  with parallel.DevicePrefetcher(eval_batches(run, files), parallel.batch_sharded(run.mesh),
                                 size=run.config.train.prefetch) as stream:
    for host_batch, batch in stream:
      trajectories, scores = eval_step(params, model_state, batch)
      yield host_batch, batch, trajectories, scores


class EvaluationStopped(Exception):
  """A stop request (SIGTERM, SIGINT) arrived during an evaluation pass; nothing was saved."""


def evaluate_state(run: Run, eval_step, state: step_lib.TrainState, workdir: str,
                   tag: str = "eval", files: str | None = None,
                   stop=lambda: False, writer: logs.ScalarWriter | None = None
                   ) -> dict[str, float]:
  """The WOMD metrics of `state` on the eval split (or `files`), flattened for logging.

  Also saves the per-group metric records as `workdir/eval/records_<tag>_<step>.npz`
  (`MotionMetricsAccumulator.save`), the input of `python -m pnf_jax.eval.report` (comparison
  tables, standard errors, hardest split). Returns `flatten_metrics` of them. On one process,
  raises EvaluationStopped when `stop()` turns true between batches (with several, every
  process must finish the pass: the records are merged across them). Process 0 draws the
  split's first `config.logging.eval_pictures` scenes (`pictures.EvalPictures`) into
  `workdir/viz/<tag>_<step>/` and, given a `writer`, TensorBoard.
  """
  scenes = _eval_pictures(run)
  if run.config.data.get("dataset") == "nuscenes":
    metrics = _evaluate_nuscenes(run, eval_step, state, workdir, tag, files, stop, scenes)
  else:
    accumulator = womd.MotionMetricsAccumulator()
    for host_batch, batch, trajectories, scores in infer(run, eval_step, state, files):
      add_records(accumulator, host_batch, batch, trajectories, scores)
      _draw(scenes, host_batch, trajectories, scores)
      if jax.process_count() == 1 and stop():
        raise EvaluationStopped
    accumulator = _merge_over_processes(accumulator, workdir)
    if jax.process_index() == 0:
      run_files.save_npz(logs.records_path(workdir, tag, int(state.step)), accumulator.save)
    metrics = flatten_metrics(accumulator)
  if scenes is not None:
    pngs = scenes.save(os.path.join(workdir, "viz", f"{tag}_{int(state.step)}"))
    if writer is not None:
      writer.write_images(int(state.step), f"{tag}/scenes", pngs)
  return metrics


def _eval_pictures(run: Run) -> pictures.EvalPictures | None:
  count = (run.config.get("logging") or {}).get("eval_pictures", 0)  # runs of older configs: 0
  if not count or jax.process_index() != 0:
    return None
  return pictures.EvalPictures(count, run.layout.timing)


def _draw(scenes: pictures.EvalPictures | None, host_batch: Batch, trajectories,
          scores) -> None:
  """Draws the batch's scenes while `scenes` wants more (its outputs come to the host only
  then)."""
  if scenes is not None and not scenes.full:
    scenes.add(host_batch, parallel.to_local(trajectories), parallel.to_local(scores))


def _evaluate_nuscenes(run: Run, eval_step, state: step_lib.TrainState, workdir: str, tag: str,
                       files: str | None, stop, scenes) -> dict[str, float]:
  """The nuScenes challenge metrics (K = 1, 5, 10) of `state`; writes the challenge JSON,
  the pooled predictions and the paper's table (`nuscenes_scoring.ChallengeScorer.write`)."""
  if jax.process_count() > 1:
    raise NotImplementedError("nuScenes evaluation runs on one process (its splits are small)")
  made = manifest.read_manifest(run.config.data.sidecar_dir) if run.uses_mllm else None
  scorer = nuscenes_scoring.ChallengeScorer(files or run.config.data.eval_files,
                                            answers_label=(made or {}).get("label", ""))
  for host_batch, _, trajectories, scores in infer(run, eval_step, state, files):
    scorer.add(host_batch, parallel.to_local(trajectories), parallel.to_local(scores))
    _draw(scenes, host_batch, trajectories, scores)
    if stop():
      raise EvaluationStopped
  return scorer.write(workdir, tag, int(state.step))[0]


def add_records(accumulator, host_batch: Batch, batch: Batch, trajectories, scores) -> None:
  """Adds one batch's per-group metric records; they are computed on the devices."""
  # Records are computed on the devices; each process keeps the rows of its own scenarios.
  # The compiler may hand some of them back replicated: laid out as the batch again first, so
  # that every process reads its own rows.
  records = scoring.group_records(batch, trajectories, scores, config=accumulator.config)
  sharding = batch.scenario_valid.sharding
  records = jax.tree.map(lambda r: jax.device_put(r, sharding), records)
  accumulator.add(jax.tree.map(parallel.to_local, records), host_batch.scenario_ids(),
                  host_batch.scenario_valid)


def flatten_metrics(accumulator: womd.MotionMetricsAccumulator) -> dict[str, float]:
  """One flat dict of floats for logging, checkpoint ranking and reports.

  Keys: the leaderboard averages (`minADE`, `minFDE`, `MissRate`, `OverlapRate`, `mAP`,
  `SoftmAP`), their jackknife standard errors over scenarios (`minADE_stderr`, ...; NaN with
  fewer than 2 scenarios), every per-type/horizon breakdown as `TYPE_VEHICLE_5/minADE`, ...,
  and `num_scenarios`.
  """
  result = accumulator.result()
  flat = dict(result.pop("leaderboard"))
  if len(accumulator.scenario_ids) >= 2:
    errors = stderr_lib.jackknife_standard_errors(accumulator)["leaderboard"]
  else:
    errors = {k: float("nan") for k in flat}
  flat.update({f"{k}_stderr": v for k, v in errors.items()})
  for breakdown, values in result.items():
    flat.update({f"{breakdown}/{k}": v for k, v in values.items()})
  flat["num_scenarios"] = float(len(accumulator.scenario_ids))
  return flat


def _merge_over_processes(accumulator, workdir: str):
  """On several hosts, process 0 pools every process's records (exchanged through workdir)."""
  if jax.process_count() == 1:
    return accumulator
  directory = os.path.join(workdir, "eval", "records")
  run_files.save_npz(os.path.join(directory, f"process{jax.process_index()}.npz"),
                     accumulator.save)
  multihost_utils.sync_global_devices("eval records written")
  parts = [run_files.load_npz(os.path.join(directory, f"process{i}.npz"),
                              womd.MotionMetricsAccumulator.load)
           for i in range(jax.process_count())]
  multihost_utils.sync_global_devices("eval records read")
  return womd.MotionMetricsAccumulator.merged(parts)


# ----------------------------------------------------------------------------------------------
# 4. Training
# ----------------------------------------------------------------------------------------------

def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, *,
                       progress_label: str = "train",
                       progress_position: int | None = None) -> dict[str, float]:
  """Trains `config.model` on `config.data.train_files`, evaluating on `eval_files` (shards,
  or `tfds:<split>` of `config.data.tfds_dir`).

  `eval_files` is the validation split: every evaluation during training reads it (and the
  checkpoints are ranked by it). `test_files`, when set, is read once, by the final state
  only (records tag "test", `workdir/eval/metrics_test_<step>.json`), so that nothing is
  chosen on it. Resumes from the latest checkpoint in `workdir/checkpoints` if there is one,
  reading the same batches an uninterrupted run would have read. Returns the final
  validation metrics.
  `progress_label` names the progress bar; `progress_position` is its terminal line when
  several runs share one terminal (`pnf_jax.train.processes`).
  """
  check_inputs(config, workdir)
  pipeline.resolve_roadgraph_samples(config.data)  # before config.json records it
  run_files.makedirs(workdir)
  _write_config(config, workdir)
  run = setup_run(config)
  c = config.train
  train_step, eval_step = jit_train_step(run), jit_eval_step(run)

  checkpointer = make_checkpointer(config, workdir)
  state, start = _restore_or_init(run, checkpointer)
  writer = logs.ScalarWriter(os.path.join(workdir, "tensorboard"),
                                      enabled=config.logging.tensorboard)
  num_params = step_lib.count_params(state.params)
  writer.write_scalars(start.step, {"model/param_count": num_params})
  logging.info("Model: %d parameters; starting at step %d on %d device(s).", num_params,
               start.step, run.mesh.devices.size)
  progress = logs.Progress(c.num_steps, start.step, config.data.batch_size,
                                    enabled=config.logging.progress_bar,
                                    description=progress_label, position=progress_position)
  if start.step:
    progress.write(f"{workdir}: resumed at step {start.step} of {c.num_steps}")

  eval_metrics: dict[str, float] = {}
  step = start.step
  leaves = jax.tree.leaves(state)  # what the jitted step takes and returns (see jit_train_step)
  del state
  with ckpt_lib.PreemptionGuard() as guard, parallel.DevicePrefetcher(
      train_batches(run, start.batches_consumed), parallel.batch_sharded(run.mesh),
      size=c.prefetch) as stream, checkpointer:
    while step < c.num_steps:
      item = stream.next(stop=lambda: guard.requested)
      if item is None:  # stopped while waiting for input: the state is the last step's
        if checkpointer.latest_step() != step:
          checkpointer.save(step, run.state(leaves), ckpt_lib.DataPosition(
              step=step, batches_consumed=step, data_seed=config.data.seed,
              process_count=jax.process_count()), force=True)
        progress.write(f"Stopped by {guard.signal_name} at step {step} while waiting for "
                       "input; checkpoint saved.")
        break
      _, batch = item
      leaves, metrics = train_step(leaves, batch)
      step += 1
      progress.update(step)

      if step % c.log_every_steps == 0 or step == c.num_steps:
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        if not np.isfinite(metrics["loss"]):
          raise FloatingPointError(f"loss is {metrics['loss']} at step {step}; the last "
                                   f"checkpoint is step {checkpointer.latest_step()}")
        writer.write_scalars(step, {**{f"train/{k}": v for k, v in metrics.items()},
                                    **{f"train/{k}": v for k, v in progress.rates(step).items()}})
        progress.update(step, postfix={"loss": metrics["loss"]})

      evaluated = step % c.eval_every_steps == 0 or step == c.num_steps
      if evaluated:
        try:
          eval_metrics = evaluate_state(run, eval_step, run.state(leaves), workdir,
                                        stop=lambda: guard.requested, writer=writer)
        except EvaluationStopped:
          evaluated, eval_metrics = False, {}  # saved below, unranked; the loop then stops
      if evaluated:
        writer.write_scalars(step, {f"eval/{k}": v for k, v in eval_metrics.items()})
        logs.write_metrics_json(workdir, "eval", step, eval_metrics,
                                         extra={"num_params": num_params})
        progress.write(f"step {step}: " + _summary(eval_metrics))
        progress.reset_clock(step)

      if (evaluated or guard.requested or step % config.checkpoint.every_steps == 0):
        position = ckpt_lib.DataPosition(step=step, batches_consumed=step,
                                         data_seed=config.data.seed,
                                         process_count=jax.process_count())
        checkpointer.save(step, run.state(leaves), position,
                          metrics=eval_metrics if evaluated else None, force=guard.requested)
      if guard.requested:
        progress.write(f"Stopped by {guard.signal_name} at step {step}; checkpoint saved.")
        break
    if not eval_metrics and not guard.requested:  # resumed a finished run: report it again
      eval_metrics = evaluate_state(run, eval_step, run.state(leaves), workdir)
    if config.data.test_files and step == c.num_steps and not guard.requested:
      test_metrics = evaluate_state(run, eval_step, run.state(leaves), workdir, tag="test",
                                    files=config.data.test_files, writer=writer)
      writer.write_scalars(step, {f"test/{k}": v for k, v in test_metrics.items()})
      logs.write_metrics_json(workdir, "test", step, test_metrics,
                              extra={"test_files": config.data.test_files})
      progress.write(f"step {step}, test split: " + _summary(test_metrics))
    writer.flush()
  writer.close()
  progress.close()
  return eval_metrics


def _restore_or_init(run: Run, checkpointer: ckpt_lib.Checkpointer
                     ) -> tuple[step_lib.TrainState, ckpt_lib.DataPosition]:
  """The latest checkpoint's state and data position, or a fresh state at step 0."""
  latest = checkpointer.latest_step()
  if latest is None:
    return run.create_state(fit_intention_points(run)), ckpt_lib.DataPosition(
        step=0, batches_consumed=0, data_seed=run.config.data.seed,
        process_count=jax.process_count())
  state, position = checkpointer.restore(latest, run.abstract_state)
  # With process_sharding "rows" the batches do not depend on the process count.
  saved_count = (jax.process_count() if run.config.data.get("process_sharding") == "rows"
                 else position.process_count)
  if (position.data_seed, saved_count) != (run.config.data.seed, jax.process_count()):
    logging.warning("Resuming with data seed %d / %d processes, saved with %d / %d: the data "
                    "order will differ from an uninterrupted run.", run.config.data.seed,
                    jax.process_count(), position.data_seed, position.process_count)
  return state, position


def check_inputs(config: ml_collections.ConfigDict, workdir: str) -> None:
  """The run's paths, checked before anything is written: a mistyped path fails before a
  workdir and its config.json exist."""
  if run_files.exists(workdir) and not run_files.isdir(workdir):
    raise NotADirectoryError(f"--workdir={workdir} is a file, not a folder")
  d = config.data
  for key in tfds_reader.SPLIT_KEYS:
    if d.get(key):
      try:
        found = split_files(d, d[key])
      except (FileNotFoundError, ValueError) as e:
        raise type(e)(f"config.data.{key}: {e}") from None
      if key == "train_files" and not any(records_lib.file_size(f) for f in found):
        raise ValueError(f"config.data.train_files: {', '.join(found[:3])} "
                         f"{'are' if len(found) > 1 else 'is'} empty: nothing to train on")
  # The TFDS splits hold the answers: only shards need sidecars.
  if config.model.pnf.enabled and tfds_reader.raw_split_keys(d) and not d.get("sidecar_dir"):
    raise ValueError(_NO_SIDECARS)
  if config.model.pnf.enabled and d.get("sidecar_dir") and not os.path.isdir(d.sidecar_dir):
    raise FileNotFoundError(f"config.data.sidecar_dir={d.sidecar_dir} is not a folder (make "
                            "the sidecars with tools/annotate.py)")


def _write_config(config: ml_collections.ConfigDict, workdir: str) -> None:
  if jax.process_index() == 0:
    run_files.write(os.path.join(workdir, "config.json"),
                    config.to_json_best_effort(indent=1, sort_keys=True))


def _summary(metrics: dict[str, float]) -> str:
  keys = ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP", "minADE_1", "minADE_5", "minFDE_1",
          "minFDE_5", "MissRate_2m_5")
  return ", ".join(f"{k} {metrics[k]:.4f}" for k in keys if k in metrics)


# ----------------------------------------------------------------------------------------------
# 5. A saved checkpoint: evaluate, predict
# ----------------------------------------------------------------------------------------------

def _inference_run(config) -> Run:
  """The run of a saved checkpoint's mode: it reads the eval split."""
  if not config.data.eval_files:
    raise ValueError(
        "config.data.eval_files is empty: pass --config.data.eval_files=... (and the run's "
        "sizes; a demo run's full config is in DIR/baseline/config.json and DIR/pnf/config.json)")
  if not tfds_reader.split_of(config.data.eval_files):
    pipeline.resolve_roadgraph_samples(config.data, files_lib.list_shards(config.data.eval_files))
  return setup_run(config)


def restore_for_inference(config, workdir) -> tuple[Run, step_lib.TrainState, int]:
  """(the run, the state of checkpoint `config.eval.checkpoint` of `workdir`, its step)."""
  run = _inference_run(config)
  with make_checkpointer(config, workdir) as checkpointer:
    step = checkpointer.resolve_step(str(config.eval.checkpoint))
    state, _ = checkpointer.restore(step, run.abstract_state)
  return run, state, step


def evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict[str, float]:
  """Evaluates the checkpoint `config.eval.checkpoint` of `workdir` on the eval split."""
  run, state, step = restore_for_inference(config, workdir)
  metrics = evaluate_state(run, jit_eval_step(run), state, workdir, tag="evaluate")
  path = logs.write_metrics_json(workdir, "evaluate", step, metrics,
                                          extra={"eval_files": config.data.eval_files})
  print(f"checkpoint step {step}: {_summary(metrics)}\nmetrics: {path}")
  return metrics


def gate_opening(config: ml_collections.ConfigDict, workdir: str
                 ) -> dict[str, dict[int, dict[str, float]]]:
  """How far the PnF gates are open at every kept checkpoint of `workdir`, on the eval split.

  "checkpoints": per checkpoint step and path (agent, scene): `<path>_gate`, the mean |alpha|
  over the answered agents / scenes of each target; `<path>_offset`, the mean norm of the offset alpha * z it
  adds; `<path>_answered`, how many rows were answered (`SceneEncoderModel.pnf_opening`, the
  evaluation parameters). "training": the same of the training batches as the run logged them
  (TensorBoard `train/pnf_*`, every `log_every_steps`; empty for runs trained before the train
  step logged them). Written to `workdir/eval/gate_opening.json`; returned.
  """
  if not config.model.pnf.enabled:
    raise ValueError("config.model.pnf.enabled is False: the run has no PnF gates to measure")
  run = _inference_run(config)
  with make_checkpointer(config, workdir) as checkpointer:
    steps = checkpointer.all_steps()
    if not steps:
      raise FileNotFoundError(f"{workdir}/checkpoints holds no checkpoint")
    states = {s: checkpointer.restore(s, run.abstract_state)[0] for s in steps}

  @jax.jit
  def opening(params, model_state, batch):
    return nnx.merge(run.graphdef, params, model_state).pnf_opening(batch)

  # Per step and path: [answered rows, sum of alpha, sum of offset norms] over the split.
  sums = {s: {} for s in steps}
  with parallel.DevicePrefetcher(eval_batches(run), parallel.batch_sharded(run.mesh),
                                 size=run.config.train.prefetch) as stream:
    for _, batch in stream:
      for s, state in states.items():
        out = jax.device_get(opening(state.eval_params(), state.model_state, batch))
        for path in ("agent", "scene"):
          n = float(out.get(f"{path}_answered", 0))
          if n > 0:
            total = sums[s].setdefault(path, np.zeros(3))
            total += (n, n * out[f"{path}_gate"], n * out[f"{path}_offset"])
  checkpoints = {}
  for s in steps:
    checkpoints[s] = {}
    for path, (n, gate, offset) in sorted(sums[s].items()):
      checkpoints[s].update({f"{path}_gate": gate / n, f"{path}_offset": offset / n,
                             f"{path}_answered": int(n)})
  training: dict[int, dict[str, float]] = {}
  prefix = "train/pnf_"
  for tag, values in logs.read_scalars(os.path.join(workdir, "tensorboard"), prefix).items():
    for s, v in values.items():
      training.setdefault(s, {})[tag[len(prefix):]] = v
  result = {"checkpoints": checkpoints, "training": dict(sorted(training.items()))}
  if jax.process_index() == 0:
    run_files.write(os.path.join(workdir, "eval", "gate_opening.json"), json.dumps(
        {k: {str(s): v for s, v in part.items()} for k, part in result.items()}, indent=1))
  return result


def predict(config: ml_collections.ConfigDict, workdir: str) -> str:
  """Writes the predictions of checkpoint `config.eval.checkpoint` on the eval split.

  Writes `workdir/predictions/predictions_step<N>_process<i>.npz` (format: pnf_jax/train/predict.py)
  and, beside it, `....records.npz`, the metric records of those predictions for
  `python -m pnf_jax.eval.report` (hardest split, comparison tables); on nuScenes instead
  `workdir/eval/nuscenes_predict_<N>.json`, the challenge's submission format (with `.md` and
  `.npz`, `ChallengeScorer.write`). Returns the first path.
  """
  run, state, step = restore_for_inference(config, workdir)
  path = os.path.join(workdir, "predictions",
                      f"predictions_step{step}_process{jax.process_index()}.npz")
  nuscenes = config.data.get("dataset") == "nuscenes"
  if nuscenes and jax.process_count() > 1:
    raise NotImplementedError("nuScenes predictions are written by one process")
  accumulator = None if nuscenes else womd.MotionMetricsAccumulator()
  scorer = nuscenes_scoring.ChallengeScorer(config.data.eval_files) if nuscenes else None
  with predict_lib.PredictionWriter(path, metadata={
      "checkpoint_step": step, "eval_files": config.data.eval_files,
      "num_params": step_lib.count_params(state.params),
      "model": json.loads(config.model.to_json_best_effort())}) as writer:
    for host_batch, batch, trajectories, scores in infer(run, jit_eval_step(run), state):
      writer.add(host_batch, parallel.to_local(trajectories), parallel.to_local(scores))
      if nuscenes:
        scorer.add(host_batch, parallel.to_local(trajectories), parallel.to_local(scores))
      else:
        add_records(accumulator, host_batch, batch, trajectories, scores)
  if nuscenes:  # the challenge's submission format, with its scores beside it
    print(f"challenge predictions: {scorer.write(workdir, 'predict', step)[1]['json']}")
  else:
    run_files.save_npz(path[:-len(".npz")] + ".records.npz", accumulator.save)
  print(f"predictions: {path}")
  return path
