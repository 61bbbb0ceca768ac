"""Checkpoints: every orbax call of the project lives here, so an orbax API move stays local.

A checkpoint holds two items:
  * `state`: the train state pytree (step, parameters, other model state, optimizer state, EMA),
    saved with `StandardSave` and restored onto the mesh's shardings;
  * `data`: a small JSON record of the input position (`DataPosition`), so that a restarted run
    reads exactly the batches an uninterrupted run would have read next.

Kept on disk: the `max_to_keep` latest checkpoints (to resume) plus the best one by the
configured evaluation metric (to evaluate or predict with `checkpoint_step="best"`). Saves are
asynchronous; a run killed mid-save leaves only an orbax tmp folder, which restore ignores, so
the previous checkpoint is used. On one host orbax's preemption helpers do not apply, so SIGTERM
is caught by `PreemptionGuard` and the loop makes a final forced save.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import signal
import threading
from typing import Any, Optional

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint._src.metadata import array_metadata_store

from pnf_jax.train import run_files

_STATE, _DATA = "state", "data"


class _QuietOrbax(logging.Filter):
  """Keeps orbax's per-save INFO lines out of the terminal (they break the progress bar), and
  its warning for saves without metrics: between evaluations that is by design (those
  checkpoints are kept by recency, not by metric)."""

  def filter(self, record: logging.LogRecord) -> bool:
    if "orbax" in record.pathname and record.levelno < logging.WARNING:
      return False
    message = record.getMessage()
    # ... and its notice that `_save_replicated_arrays_whole` replaced the jax.Array handler.
    return "did not provide metrics" not in message and "overriding jax.Array" not in message


logging.getLogger("absl").addFilter(_QuietOrbax())


@dataclasses.dataclass(frozen=True)
class DataPosition:
  """Where the input stream stands after a checkpointed step.

  Attributes:
    step: optimizer steps done.
    batches_consumed: batches this process has read from `iterate_batches` (its `start_batch`
      on resume).
    data_seed: the shuffle seed of the training stream; a resume with another seed would not
      reproduce the uninterrupted run.
    process_count: processes feeding the run; per-process streams depend on it.
  """
  step: int
  batches_consumed: int
  data_seed: int
  process_count: int


@functools.cache  # once per process
def _save_replicated_arrays_whole() -> None:
  """On one process, saves each replicated array from one device instead of splitting it.

  orbax's default (replica-parallel saving, meant for many hosts writing one array together)
  slices every replicated array into one piece per device with an eagerly dispatched (and
  compiled) slice op each. On one process that buys nothing and makes every save of a small
  model several times slower. The files written are the same.
  """
  if jax.process_count() == 1:
    ocp.type_handlers.register_type_handler(
        jax.Array, ocp.type_handlers.ArrayHandler(
            use_replica_parallel=False, array_metadata_store=array_metadata_store.Store()),
        override=True)


class Checkpointer:
  """Saves and restores train states under `directory` (one sub-folder per step)."""

  def __init__(self, directory: str, *, max_to_keep: int, best_metric: str = "",
               best_mode: str = "min", async_save: bool = True):
    """Opens (or creates) the checkpoint folder.

    Args:
      directory: the folder of step sub-folders.
      max_to_keep: how many of the latest checkpoints to keep.
      best_metric: key of the metrics dict passed to `save` that ranks checkpoints; '' keeps no
        best checkpoint beyond the latest ones.
      best_mode: 'min' (lower is better, e.g. minADE) or 'max' (e.g. mAP).
      async_save: write in a background thread while training continues.
    """
    if best_mode not in ("min", "max"):
      raise ValueError(f"best_mode must be 'min' or 'max', got {best_mode!r}")
    if max_to_keep < 1:
      raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
    self._best_metric = best_metric
    _save_replicated_arrays_whole()
    policies: list[Any] = [ocp.checkpoint_managers.LatestN(n=max_to_keep)]
    best_fn = None
    if best_metric:
      best_fn = lambda metrics: float(metrics[best_metric])  # noqa: E731
      policies.append(ocp.checkpoint_managers.BestN(
          get_metric_fn=best_fn, reverse=best_mode == "min", n=1,
          keep_checkpoints_without_metrics=False))
    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
        best_fn=best_fn, best_mode=best_mode,
        enable_async_checkpointing=async_save, create=True)
    self._manager = ocp.CheckpointManager(run_files.absolute(directory), options=options,
                                          item_names=(_STATE, _DATA))

  @property
  def directory(self) -> str:
    return os.fspath(self._manager.directory)

  def all_steps(self) -> list[int]:
    return list(self._manager.all_steps())

  def latest_step(self) -> Optional[int]:
    return self._manager.latest_step()

  def best_step(self) -> Optional[int]:
    """The best step by `best_metric` among checkpoints saved with metrics (else the latest)."""
    if not self._best_metric:
      return self.latest_step()
    return self._manager.best_step()

  def resolve_step(self, which: str) -> int:
    """Turns 'latest', 'best' or a step number (as a string) into a saved step.

    Raises:
      FileNotFoundError: if there is no such checkpoint.
    """
    if which == "latest":
      step = self.latest_step()
    elif which == "best":
      step = self.best_step()
    else:
      step = int(which)
      if step not in self.all_steps():
        step = None
    if step is None:
      raise FileNotFoundError(f"no checkpoint {which!r} in {self.directory} "
                              f"(saved steps: {self.all_steps()})")
    return step

  def save(self, step: int, state: Any, position: DataPosition,
           metrics: Optional[dict[str, float]] = None, force: bool = False) -> None:
    """Starts saving `state` at `step` (returns before the write ends when async)."""
    if metrics is not None:
      metrics = {k: float(v) for k, v in metrics.items()}
    self._manager.save(
        step, args=ocp.args.Composite(**{
            _STATE: ocp.args.StandardSave(state),
            _DATA: ocp.args.JsonSave(dataclasses.asdict(position))}),
        metrics=metrics, force=force)

  def restore(self, step: int, abstract_state: Any) -> tuple[Any, DataPosition]:
    """Restores the state saved at `step` onto the shardings of `abstract_state`.

    Args:
      step: a saved step.
      abstract_state: a pytree of `jax.ShapeDtypeStruct` with `sharding` set, e.g. from
        `jax.eval_shape` of the state constructor.
    """
    restored = self._manager.restore(
        step, args=ocp.args.Composite(**{
            _STATE: ocp.args.StandardRestore(abstract_state),
            _DATA: ocp.args.JsonRestore()}))
    return restored[_STATE], DataPosition(**restored[_DATA])

  def wait_until_finished(self) -> None:
    """Blocks until every pending asynchronous save is on disk."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    self._manager.wait_until_finished()
    self._manager.close()

  def __enter__(self) -> "Checkpointer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def with_sharding(abstract_tree: Any, sharding: jax.sharding.Sharding) -> Any:
  """Attaches `sharding` to every leaf of an abstract (ShapeDtypeStruct) pytree."""
  return jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract_tree)


class PreemptionGuard:
  """Turns SIGTERM and SIGINT into a flag the training loop polls, so it saves and stops.

  A second SIGINT interrupts at once (KeyboardInterrupt). Only the main thread may install
  signal handlers; elsewhere the guard is inert (and says so). The previous handlers are
  restored on exit.
  """

  SIGNALS = (signal.SIGTERM, signal.SIGINT)

  def __init__(self):
    self._event = threading.Event()
    self._previous: dict[int, Any] = {}
    self.signal_name = ""

  @property
  def requested(self) -> bool:
    return self._event.is_set()

  def _handle(self, signum, frame) -> None:
    if signum == signal.SIGINT and self._event.is_set():
      raise KeyboardInterrupt
    del frame
    self.signal_name = signal.Signals(signum).name
    logging.warning("Received %s: saving a final checkpoint and stopping (at the next step, "
                    "or within a second when waiting for input).", self.signal_name)
    self._event.set()

  def __enter__(self) -> "PreemptionGuard":
    if threading.current_thread() is threading.main_thread():
      for sig in self.SIGNALS:
        self._previous[sig] = signal.signal(sig, self._handle)
    else:
      logging.warning("Not on the main thread: SIGTERM will not trigger a final checkpoint.")
    return self

  def __exit__(self, *exc) -> None:
    for sig, previous in self._previous.items():
      signal.signal(sig, previous)
    self._previous = {}
