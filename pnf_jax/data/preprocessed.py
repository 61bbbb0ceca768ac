"""Preprocessed training shards: each WOMD shard's transformed scenarios, stored once on disk.

With `data.preprocessed_dir` set, training reads, parses and transforms each of its shards once
(MLLM sidecars joined) into a file of that folder; every later epoch and run reads those files
instead, and decoding a scenario is a copy of its bytes. This is what
MTR and UniTraj do with their preprocessing scripts, here done by the training run itself and
checked against its inputs on every start.

Record format: one TFRecord per scenario (the raw shard's records, in its order, one for one),
holding the little-endian bytes of every stored field (`stored_fields`: the training batch's
flat fields, then the transform's counters) concatenated in that order. Every field has a
fixed size for a layout, so a batch of records decodes with one `decode_raw`, then a slice and
a bitcast per field.

Packed (`data.pack_targets`, `pack_targets`): a record is a row of T targets taken in order
from the shard's consecutive scenarios rather than one scenario's, so that no slot but a file's
last few is padding and every decoded byte is an example's. For agent-centric data whose
scenarios fill few of their T slots (a nuScenes sample has a few challenge instances) this
reads and trains on more examples per byte; the rows are the files' own, not the raw shards'.

Files: `<preprocessed_dir>/v<FORMAT_VERSION>-<settings digest>/<shard name>-<path
digest>.tfrecord`, and a `.json` beside it naming what it was made from (the shard's and its
sidecar's path, size and mtime, the record count, the corrupt records skipped; packed, the
counts of scenarios, targets and scenarios without one). The settings
digest covers the layout (with the records' timing) and the parse settings. FORMAT_VERSION
names what the code writes:
bump it by hand whenever the bytes of a scenario change (a field, its shape or dtype, or what
the transform or the sidecar join computes), and old folders are never read again;
tests/data/test_preprocessed.py fails when the stored fields' names, shapes or dtypes change and
the version does not; a change of values only is the author's to notice.
A file is written under a temporary name and renamed, and its `.json` comes last: a build
killed at any moment leaves no file that a later run would read, and the shards it finished
are kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import Any, Callable, Iterable

import numpy as np
import tensorflow as tf

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import womd_spec

FORMAT_VERSION = 3

# Stored after the training fields of `batch_spec(training=True)` (whose tracks are empty, so
# they cost no bytes here): the transform's counters (`batch.COUNTERS`), for the pipeline's
# stats.
_COUNTER_PREFIX = "counters/"
# Chunks of stored rows: (training fields, counters), dicts of numpy arrays [n, ...].
Rows = Iterable[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]


def stored_fields(layout: batch_lib.BatchLayout) -> list[tuple[str, tuple[int, ...], np.dtype]]:
  """(name, per-scenario shape, dtype) of every stored field, in record order."""
  spec = batch_lib.flatten(batch_lib.batch_spec(layout, 1, training=True))
  fields = [(name, tuple(s.shape[1:]), np.dtype(s.dtype)) for name, s in sorted(spec.items())
            if not name.startswith(batch_lib.EVAL_ONLY_PART + "/")]
  return fields + [(_COUNTER_PREFIX + name, shape, dtype) for name, shape, dtype in batch_lib.COUNTERS]


def record_bytes(layout: batch_lib.BatchLayout) -> int:
  """The size of one stored scenario."""
  return sum(math.prod(shape) * dtype.itemsize for _, shape, dtype in stored_fields(layout))


def format_folder(layout: batch_lib.BatchLayout, data_config) -> str:
  """Names the folder of one format: the code's FORMAT_VERSION, then a digest of the stored
  fields (the layout's) and the parse settings."""
  settings = dict(fields=[(n, s, str(d)) for n, s, d in stored_fields(layout)],
                  num_roadgraph_samples=data_config.num_roadgraph_samples,
                  skip_corrupt=data_config.skip_corrupt)
  if layout.timing != womd_spec.WOMD_TIMING:  # WOMD's folders keep the names they had
    settings["timing"] = dataclasses.asdict(layout.timing)
  if data_config.get("pack_targets"):
    settings["pack_targets"] = True
  digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
  return f"v{FORMAT_VERSION}-{digest}"


def shard_path(shard: str, preprocessed_dir: str, folder: str) -> str:
  """Where `shard`'s preprocessed file lives (its name, plus a digest of its full path so that
  shards of the same name in two folders do not collide)."""
  tag = hashlib.sha256(shard.encode()).hexdigest()[:8]
  name = os.path.basename(shard.rstrip("/"))
  return os.path.join(os.path.expanduser(preprocessed_dir), folder, f"{name}-{tag}.tfrecord")


def read_manifest(path: str) -> dict[str, Any] | None:
  """The `.json` beside a preprocessed file, or None if it is missing or unreadable."""
  try:
    with tf.io.gfile.GFile(path + ".json") as f:
      return json.loads(f.read())
  except (tf.errors.NotFoundError, ValueError):
    return None


def write(path: str, rows: Rows, layout: batch_lib.BatchLayout,
          manifest: Callable[[], dict[str, Any]]) -> dict[str, Any]:
  """Writes `rows` (chunks: (training fields, counters), dicts of numpy arrays [n, ...]) to
  `path` under a temporary name and renames it, then writes `manifest()` (called once the rows
  are consumed) with the record count beside it; returns what it wrote there."""
  fields = stored_fields(layout)
  size = record_bytes(layout)
  tf.io.gfile.makedirs(os.path.dirname(path))
  temporary = f"{path}.tmp-{os.getpid()}"
  count = 0
  try:
    with tf.io.TFRecordWriter(temporary) as writer:
      for values, counters in rows:
        chunk = {**values, **{_COUNTER_PREFIX + k: v for k, v in counters.items()}}
        records = np.concatenate(
            [np.ascontiguousarray(chunk[name], dtype.newbyteorder("<")).reshape(
                len(chunk[name]), -1).view(np.uint8) for name, _, dtype in fields], axis=1)
        assert records.shape[1] == size, (records.shape, size)  # a chunk of another layout
        for record in records:
          writer.write(record.tobytes())
        count += len(records)
  except BaseException:
    tf.io.gfile.remove(temporary)  # a failed read of the shard leaves nothing behind
    raise
  tf.io.gfile.rename(temporary, path, overwrite=True)
  manifest = {**manifest(), "records": count}
  with tf.io.gfile.GFile(f"{temporary}.json", "w") as f:  # runs that start at once: their own
    f.write(json.dumps(manifest, indent=1))
  tf.io.gfile.rename(f"{temporary}.json", path + ".json", overwrite=True)
  return manifest


def pack_targets(rows: Rows, tally: dict[str, int]) -> Rows:
  """One file's chunks of scenarios, in record order -> chunks of packed rows (`write`'s
  input, `data.pack_targets`): the valid targets in their order, T to a row, so that every
  slot holds an example but the last row's spare ones, which repeat one of the file's padding
  slots (a file with a spare slot has one). A row's scenario_id is its first target's
  scenario's; a scenario's counters go to the row of its first target. Scenarios without a
  target are left out, their counters with them; `tally` gets the counts of scenarios, of
  targets and of scenarios without one."""
  tally.update(scenarios=0, targets=0, scenarios_without_target=0)
  pending: list[dict[str, np.ndarray]] = []  # per-target fields [k, ...] not yet in a row
  padding: dict[str, np.ndarray] | None = None
  per_target = None
  for values, counters in rows:
    valid = np.asarray(values["targets/valid"], bool)  # [n,T]
    n, t = valid.shape
    if per_target is None:
      per_target = [k for k in values if k not in batch_lib.ROW_FIELDS and
                    not k.startswith(batch_lib.EVAL_ONLY_PART + "/")]
    scenario, slot = np.nonzero(valid)  # row-major: each scenario's targets in slot order
    first = np.r_[True, scenario[1:] != scenario[:-1]] if len(scenario) else np.zeros(0, bool)
    taken = {k: values[k][scenario, slot] for k in per_target}
    taken["scenario_id"] = values["scenario_id"][scenario]
    for k, v in counters.items():
      taken[_COUNTER_PREFIX + k] = np.where(first, v[scenario], 0).astype(v.dtype)
    if padding is None and not valid.all():
      spare = np.argwhere(~valid)[0]
      padding = {k: values[k][spare[0], spare[1]] for k in per_target}
      padding["scenario_id"] = np.zeros_like(values["scenario_id"][0])
      padding.update({_COUNTER_PREFIX + k: np.zeros((), v.dtype) for k, v in counters.items()})
    tally["scenarios"] += n
    tally["targets"] += len(scenario)
    tally["scenarios_without_target"] += n - len(np.unique(scenario))
    pending.append(taken)
    ready = sum(len(c["scenario_id"]) for c in pending) // t * t
    if ready:
      yield _rows_of(pending, ready, t)
  left = sum(len(c["scenario_id"]) for c in pending)
  if left:
    fill = {k: np.repeat(v[None], t - left, axis=0) for k, v in padding.items()}
    pending.append(fill)
    yield _rows_of(pending, t, t)


def _rows_of(pending: list[dict[str, np.ndarray]], count: int, t: int
             ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
  """The first `count` (a multiple of t) targets of `pending` as count / t rows; the rest stay
  in `pending`."""
  joined = {k: np.concatenate([c[k] for c in pending]) for k in pending[0]}
  pending[:] = [{k: v[count:] for k, v in joined.items()}]
  values, counters = {}, {}
  for k, v in joined.items():
    v = v[:count].reshape((count // t, t) + v.shape[1:])
    if k.startswith(_COUNTER_PREFIX):
      counters[k[len(_COUNTER_PREFIX):]] = v.sum(axis=1, dtype=v.dtype)
    elif k == "scenario_id":
      values[k] = v[:, 0]
    else:
      values[k] = v
  values["scenario_valid"] = np.ones(count // t, bool)
  return values, counters


def decode(serialized: tf.Tensor, layout: batch_lib.BatchLayout
           ) -> tuple[dict[str, tf.Tensor], dict[str, tf.Tensor]]:
  """Stored records [B] -> (training fields, counters) of `stored_fields`, each [B, ...]."""
  size = record_bytes(layout)
  raw = tf.io.decode_raw(serialized, tf.uint8)  # [B,size]; fails unless all are one size
  with tf.control_dependencies([tf.debugging.assert_equal(
      tf.shape(raw)[1], size, message=f"a preprocessed record is not {size} bytes, the size "
      "of this layout's scenario")]):
    raw = tf.identity(raw)
  rows = tf.shape(raw)[0]  # not -1 in the reshapes: a field may have no values
  out, offset = {}, 0
  for name, shape, dtype in stored_fields(layout):
    count = math.prod(shape)
    part = raw[:, offset:offset + count * dtype.itemsize]
    offset += count * dtype.itemsize
    if dtype == np.bool_:
      value = tf.cast(part, tf.bool)
    elif dtype.itemsize == 1:
      value = tf.bitcast(part, tf.as_dtype(dtype))
    else:
      value = tf.bitcast(tf.reshape(part, [rows, count, dtype.itemsize]), tf.as_dtype(dtype))
    out[name] = tf.reshape(value, tf.concat([[rows], tf.constant(shape, tf.int32)], 0))
  counters = {k[len(_COUNTER_PREFIX):]: out.pop(k) for k in list(out)
              if k.startswith(_COUNTER_PREFIX)}
  return out, counters


def usable_manifest(path: str, source: str, sidecar: str) -> tuple[dict[str, Any] | None, str]:
  """(the manifest of the preprocessed file at `path`, "") when that file can be read, else
  (None, why not): `source` and `sidecar` are the identities (path|size|mtime) of the shard
  and sidecar it must come from."""
  manifest = read_manifest(path)
  if manifest is None or not tf.io.gfile.exists(path):
    return None, "not built yet"
  if manifest.get("source") != source:
    return None, f"the shard changed (it was made from {manifest.get('source')})"
  if manifest.get("sidecar") != sidecar:
    return None, ("the MLLM sidecar changed (it was made from "
                  f"{manifest.get('sidecar') or 'none'})")
  return manifest, ""
