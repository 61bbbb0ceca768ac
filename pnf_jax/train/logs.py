"""What a run reports: TensorBoard event files, a terminal progress bar, metrics JSON files.

Layout under the workdir:
  tensorboard/             event files (tf.summary): train scalars, eval metrics, param count,
                           the evaluations' scene pictures (tag eval/scenes)
  viz/<tag>_<step>/<scenario id>.png  those pictures (`pnf_jax.train.pictures`)
  eval/metrics_<tag>_<step>.json  one file per evaluation (see `write_metrics_json`)
  eval/metrics.jsonl       the same records appended, one line per evaluation
  eval/records_<tag>_<step>.npz  the evaluation's per-group metric records (`records_path`)
Only process 0 writes; other processes get inert writers.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any, Mapping, Optional, Sequence

import jax
import numpy as np
import tqdm

from pnf_jax.mllm.images import codec
from pnf_jax.train import run_files


def _is_writer_process() -> bool:
  return jax.process_index() == 0


class ScalarWriter:
  """Writes scalars, text and images to TensorBoard event files under `logdir` (process 0
  only).

  Uses TF's core `tf.summary.write` with the scalar/text/image plugin metadata, so no
  `tensorboard` package is needed to write (only to view: `pip install tensorboard`).
  """

  def __init__(self, logdir: str, enabled: bool = True):
    self._writer = None
    if enabled and _is_writer_process():
      import tensorflow as tf  # the input pipeline already needs TF; keep it out of import time
      from tensorflow.core.framework import summary_pb2  # pylint: disable=g-import-not-at-top
      self._tf = tf
      self._metadata = {
          plugin: summary_pb2.SummaryMetadata(
              plugin_data=summary_pb2.SummaryMetadata.PluginData(plugin_name=plugin))
          for plugin in ("scalars", "text", "images")}
      self._writer = tf.summary.create_file_writer(logdir)

  def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
    if self._writer is None:
      return
    with self._writer.as_default(step=step):
      for name, value in scalars.items():
        value = float(value)
        if math.isfinite(value):
          self._tf.summary.write(name, self._tf.constant(value, self._tf.float32),
                                 metadata=self._metadata["scalars"])

  def write_text(self, step: int, name: str, text: str) -> None:
    if self._writer is None:
      return
    with self._writer.as_default(step=step):
      self._tf.summary.write(name, self._tf.constant(text), metadata=self._metadata["text"])

  def write_images(self, step: int, name: str, pngs: Sequence[bytes]) -> None:
    """PNG-encoded images under one tag: the image plugin's tensor, [width, height, png...]
    (the width and height of the first image)."""
    if self._writer is None or not pngs:
      return
    width, height = codec.size_of(pngs[0])
    with self._writer.as_default(step=step):
      self._tf.summary.write(name, self._tf.constant([str(width).encode(),
                                                      str(height).encode(), *pngs]),
                             metadata=self._metadata["images"])

  def flush(self) -> None:
    if self._writer is not None:
      self._writer.flush()

  def close(self) -> None:
    if self._writer is not None:
      self._writer.close()
      self._writer = None


def read_scalars(logdir: str, prefix: str = "") -> dict[str, dict[int, float]]:
  """{tag: {step: value}} of the scalars `ScalarWriter` wrote into `logdir` whose tag starts
  with `prefix` (every event file: a resumed run's steps logged twice keep the later file's)."""
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  out: dict[str, dict[int, float]] = {}
  for path in sorted(run_files.listdir(logdir)):
    if not path.startswith("events.out.tfevents."):
      continue
    for event in tf.compat.v1.train.summary_iterator(os.path.join(logdir, path)):
      for value in event.summary.value:
        if value.tag.startswith(prefix) and value.HasField("tensor"):
          out.setdefault(value.tag, {})[int(event.step)] = float(
              tf.make_ndarray(value.tensor))
  return out


def _jsonable(value: Any) -> Any:
  if isinstance(value, Mapping):
    return {str(k): _jsonable(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_jsonable(v) for v in value]
  if isinstance(value, (np.generic, np.ndarray, jax.Array)):
    value = np.asarray(value)
    return value.item() if value.ndim == 0 else value.tolist()
  if isinstance(value, float) and not math.isfinite(value):
    return None  # JSON has no NaN / inf
  return value


def write_metrics_json(workdir: str, tag: str, step: int, metrics: Mapping[str, Any],
                       extra: Optional[Mapping[str, Any]] = None) -> Optional[str]:
  """Writes one evaluation's metrics to `eval/metrics_<tag>_<step>.json` and `eval/metrics.jsonl`.

  The record is {"tag", "step", "time", "metrics": {...}, **extra}; non-finite numbers become
  null. Returns the JSON path (None on processes other than 0).
  """
  if not _is_writer_process():
    return None
  directory = os.path.join(workdir, "eval")
  record = {"tag": tag, "step": int(step), "time": time.time(), "metrics": _jsonable(metrics),
            **_jsonable(dict(extra or {}))}
  path = run_files.write(os.path.join(directory, f"metrics_{tag}_{int(step)}.json"),
                         json.dumps(record, indent=1, sort_keys=True))
  run_files.append_line(os.path.join(directory, "metrics.jsonl"),
                        json.dumps(record, sort_keys=True))
  return path


def records_path(workdir: str, tag: str, step: int) -> str:
  """Where `train.evaluate_state` saves the metric records of an evaluation (its folder made)."""
  run_files.makedirs(os.path.join(workdir, "eval"))
  return records_file(workdir, tag, step)


def records_file(workdir: str, tag: str, step: int) -> str:
  """`records_path` without making its folder: to look for a finished evaluation."""
  return os.path.join(workdir, "eval", f"records_{tag}_{step}.npz")


class Progress:
  """A terminal progress bar with ETA over optimizer steps, and a throughput meter.

  `update(step)` moves the bar; `rates(step)` returns steps/s and examples/s since the last
  call (for the logged scalars).
  """

  def __init__(self, total_steps: int, start_step: int, examples_per_step: int,
               enabled: bool = True, description: str = "train", position: int | None = None):
    self._examples_per_step = examples_per_step
    self._bar = None
    if enabled and _is_writer_process():
      self._bar = tqdm.tqdm(total=total_steps, initial=start_step, desc=description,
                            position=position, unit="step", dynamic_ncols=True, file=sys.stderr,
                            mininterval=1.0 if sys.stderr.isatty() else 10.0)
    self._last_step, self._last_time = start_step, time.perf_counter()
    self._shown = start_step
    # Runs sharing a terminal (side by side) name themselves in every line they print.
    self._prefix = "" if description == "train" else f"[{description}] "

  def update(self, step: int, postfix: Optional[Mapping[str, float]] = None) -> None:
    if self._bar is None:
      return
    self._bar.update(step - self._shown)
    self._shown = step
    if postfix:
      self._bar.set_postfix({k: f"{float(v):.4g}" for k, v in postfix.items()}, refresh=False)

  def rates(self, step: int) -> dict[str, float]:
    now = time.perf_counter()
    elapsed = max(now - self._last_time, 1e-9)
    steps = step - self._last_step
    self._last_step, self._last_time = step, now
    return {"steps_per_sec": steps / elapsed,
            "examples_per_sec": steps * self._examples_per_step / elapsed}

  def reset_clock(self, step: int) -> None:
    """Restarts the rate clock (e.g. after an evaluation, so it is not counted as training)."""
    self._last_step, self._last_time = step, time.perf_counter()

  def write(self, message: str) -> None:
    """Prints a line without breaking the bar."""
    message = self._prefix + message
    if self._bar is not None:
      self._bar.write(message, file=sys.stderr)
    elif _is_writer_process():
      print(message, file=sys.stderr)

  def close(self) -> None:
    if self._bar is not None:
      self._bar.close()
      self._bar = None
