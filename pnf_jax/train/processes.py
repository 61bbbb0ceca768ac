"""Training runs in child processes, side by side (the demo's baseline and +PnF runs on CPU).

XLA on CPU runs the demo's small train step on about one core (its ops are too small to split
over threads), so on a host with two or more cores two runs in two processes take little longer
than one, with the same report bit for bit (docs/benchmarks.md). Side by side their memory
adds up: each child hands its retained heap's free pages back every TRIM_INTERVAL_S.

Each child is a fresh interpreter (multiprocessing "spawn": nothing of the parent's JAX or
TensorFlow state, no forked threads); it applies the process-heap policy before JAX starts
(`host_memory`), does its spec's `prepare` work, runs `train.train_and_evaluate` and sends
back its final metrics and peak RSS.
A run that fails raises `RunFailed` naming it, after the other runs were stopped with SIGTERM
(which saves a checkpoint); re-running resumes every run from its last checkpoint. SIGTERM or
Ctrl-C to the parent stops its runs the same way (none trains on as an orphan).

This module imports no JAX or TensorFlow itself, so that the children start clean.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import resource
import signal
import threading
import time
import traceback
from multiprocessing import connection
from typing import Any, Callable, Optional, Sequence

import ml_collections
from absl import logging

from pnf_jax.train import host_memory


class RunFailed(RuntimeError):
  """A training run (or other work) in a child process raised or was killed."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """One run: `config` (a ConfigDict or its dict) trained into `workdir`; `name` labels it.

  `prepare`, if set, is work only this run needs, done in its process before it trains (the
  demo's MLLM annotation for the +PnF run, while the baseline already starts): a picklable
  callable of no arguments, e.g. `functools.partial` of a module-level function; its result is
  ignored (`run_prepare`).
  """
  name: str
  config: Any
  workdir: str
  prepare: Optional[Callable[[], Any]] = None


@dataclasses.dataclass(frozen=True)
class RunResult:
  metrics: dict[str, float]  # the final evaluation (train.train_and_evaluate's return value)
  peak_rss_mb: float  # the child's peak resident memory
  prepare_s: float = 0.0  # seconds of the spec's `prepare` work


def usable_cores() -> int:
  """CPU cores this process may run on (its affinity mask where the OS has one)."""
  try:
    return len(os.sched_getaffinity(0))
  except AttributeError:  # macOS, Windows
    return os.cpu_count() or 1


def side_by_side_possible(num_runs: int = 2, min_available_gb: float = 0.0) -> bool:
  """Whether `num_runs` runs gain from running side by side: a CPU-only host with a core each
  and at least `min_available_gb` of available memory (unknown memory counts as too little
  when a minimum is asked for).

  With a JAX GPU/TPU plugin installed the runs go one after the other: two processes would
  compete for the same accelerator (and each would pre-allocate most of its memory).
  """
  if host_memory.accelerator_plugin_installed() or usable_cores() < num_runs:
    return False
  if min_available_gb > 0:
    available = host_memory.available_memory_gb()
    return available is not None and available >= min_available_gb
  return True


TRIM_INTERVAL_S = 15.0


def _release_free_memory_every(seconds: float) -> None:
  while True:
    time.sleep(seconds)
    host_memory.release_free_memory()


def _peak_rss_mb() -> float:
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux


def run_prepare(prepare: Optional[Callable[[], Any]]) -> float:
  """Does a RunSpec's `prepare` work, if any, in this process; returns its seconds."""
  t0 = time.perf_counter()
  if prepare is not None:
    prepare()
  return time.perf_counter() - t0


def _train_run(config_dict: dict, workdir: str, label: str, position: int, verbosity: int,
               prepare: Optional[Callable[[], Any]]) -> tuple[dict[str, float], float]:
  """A child's run: `prepare`, then training; returns (final metrics, seconds of `prepare`)."""
  host_memory.retain_freed_memory_on_cpu()  # before JAX and TensorFlow start their threads
  # Side by side, the runs' memory adds up: hand the retained heap's free pages (compilation,
  # the first epoch's parsing) back now and then instead of keeping its high-water mark.
  threading.Thread(target=_release_free_memory_every, args=(TRIM_INTERVAL_S,),
                   daemon=True).start()
  logging.set_verbosity(verbosity)
  prepare_s = run_prepare(prepare)
  # The training code (JAX, TensorFlow) loads only now, after the heap policy above.
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  metrics = train.train_and_evaluate(ml_collections.ConfigDict(config_dict), workdir,
                                     progress_label=label, progress_position=position)
  return metrics, prepare_s


def _call_child(target, args: tuple, conn: connection.Connection) -> None:
  """A child's main: sends ("ok", result, peak RSS MB) or ("error", traceback, peak)."""
  try:
    conn.send(("ok", target(*args), _peak_rss_mb()))
  except BaseException:  # pylint: disable=broad-except
    conn.send(("error", traceback.format_exc(), _peak_rss_mb()))
    raise
  finally:
    conn.close()


def _receive(receive: connection.Connection) -> tuple[str, Any, float]:
  try:
    return receive.recv()
  except EOFError:  # killed before it could answer (e.g. out of memory)
    return "killed", None, 0.0


def _failure(what: str, process, status: str, payload: Any, hint: str = "") -> RunFailed:
  why = (f"raised:\n{payload}" if status == "error" else
         f"was killed (exit code {process.exitcode}; out of memory?)")
  return RunFailed(f"{what} ({process.name}) {why}{hint}")


def train_side_by_side(specs: Sequence[RunSpec]) -> dict[str, RunResult]:
  """Trains every spec in its own child process at once; returns each run's result by name.

  Blocks until all finish. The children write their progress bars one line each (tqdm
  positions 0, 1, ...) and their logs to this process's stdout/stderr.
  """
  results, failures = train_in_pool(specs, len(specs))
  assert not failures  # the first failure raised
  return results


def train_in_pool(specs: Sequence[RunSpec], parallel: int, keep_going: bool = False,
                  on_done: Optional[Callable[[str, Optional[RunResult]], None]] = None
                  ) -> tuple[dict[str, RunResult], dict[str, str]]:
  """Trains the specs in child processes, `parallel` at a time, in their order.

  Returns ({name: result}, {name: why it failed}). A failure raises RunFailed at once (the
  other runs stopped with SIGTERM, which saves their checkpoints) unless `keep_going`: then
  the others go on and the failure is returned. `on_done(name, result or None)` is called as
  each run ends.
  """
  if parallel < 1:
    raise ValueError(f"parallel={parallel}: at least one run at a time")
  with _stopped_by_sigterm():
    return _train_in_pool(specs, parallel, keep_going, on_done)


class _Terminated(BaseException):
  """SIGTERM reached this process while its runs train."""


@contextlib.contextmanager
def _stopped_by_sigterm():
  """SIGTERM to this process stops it as Ctrl-C does: its children are sent SIGTERM (and save
  their checkpoints) before it exits, instead of training on as orphans."""
  if threading.current_thread() is not threading.main_thread():
    yield
    return

  def stop(signum, frame):
    del signum, frame
    raise _Terminated()

  previous = signal.signal(signal.SIGTERM, stop)
  try:
    yield
  except _Terminated:
    raise SystemExit(128 + signal.SIGTERM) from None
  finally:
    signal.signal(signal.SIGTERM, previous)


def _train_in_pool(specs, parallel, keep_going, on_done):
  ctx = multiprocessing.get_context("spawn")
  running: dict[Any, tuple[str, Any, int]] = {}  # receiving end -> (name, process, slot)
  pending = list(specs)
  results: dict[str, RunResult] = {}
  failures: dict[str, str] = {}
  try:
    while pending or running:
      free = sorted(set(range(parallel)) - {slot for _, _, slot in running.values()})
      while pending and free:
        spec, slot = pending.pop(0), free.pop(0)
        receive, send = ctx.Pipe(duplex=False)
        config = spec.config if isinstance(spec.config, dict) else spec.config.to_dict()
        process = ctx.Process(target=_call_child, name=f"pnf_jax-{spec.name}",
                              args=(_train_run, (config, spec.workdir, spec.name, slot,
                                                 logging.get_verbosity(), spec.prepare), send))
        process.start()
        send.close()  # the child holds the only sending end: its exit ends our receive
        running[receive] = (spec.name, process, slot)
      for receive in connection.wait(list(running)):
        name, process, _ = running.pop(receive)
        status, payload, peak = _receive(receive)
        receive.close()
        process.join()
        if status != "ok":
          error = _failure(f"training run {name!r}", process, status, payload,
                           "\nIts workdir keeps every checkpoint it saved; re-run to resume.")
          if not keep_going:
            raise error
          failures[name] = str(error)
          if on_done:
            on_done(name, None)
          continue
        metrics, prepare_s = payload
        results[name] = RunResult(metrics=metrics, peak_rss_mb=peak, prepare_s=prepare_s)
        if on_done:
          on_done(name, results[name])
    return results, failures
  finally:
    # On a failure or an interrupt, stop the others: SIGTERM makes a run save and exit.
    for _, process, _ in running.values():
      if process.is_alive():
        process.terminate()
    for receive, (_, process, _) in running.items():
      process.join(timeout=120)
      receive.close()


def call_in_child(name: str, target, *args) -> tuple[Any, float]:
  """Runs `target(*args)` in a fresh interpreter; returns (its result, the child's peak RSS MB).

  For work whose libraries this process need not keep: the demo prepares its data there, so
  that TensorFlow is not loaded in the process that waits while the runs train (its pages would
  count in the summed RSS of the side-by-side runs). `target` must be a module-level function
  and its arguments and result picklable; a failure raises RunFailed with the child's traceback.
  """
  ctx = multiprocessing.get_context("spawn")
  receive, send = ctx.Pipe(duplex=False)
  process = ctx.Process(target=_call_child, name=f"pnf_jax-{name}", args=(target, args, send))
  process.start()
  send.close()
  try:
    status, payload, peak = _receive(receive)
    process.join()
  finally:
    receive.close()
    if process.is_alive():  # interrupted while it works: stop it (generated shards are kept)
      process.terminate()
      process.join(timeout=60)
  if status != "ok":
    raise _failure(repr(name), process, status, payload)
  return payload, peak
