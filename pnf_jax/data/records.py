"""Reading shards' records: corruption named by file and record, record counts, schema checks.

tf.data's record reader stops at a bad CRC or a truncation without naming the file; the
functions here name it (and the record), count the records of a shard without parsing them
(cached per file version, for resuming mid-epoch), and diagnose a schema fault record by
record. All of them are for the error path or run once per file, never per batch.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import pathlib
import re
import threading
from typing import Any, Iterator, Sequence

import numpy as np
import tensorflow as tf
from google.protobuf import message as message_lib

from pnf_jax.data import paths
from pnf_jax.data import womd_spec


class CorruptRecordError(IOError):
  """A TFRecord failed its CRC or was truncated; names the file and the record index."""


@dataclasses.dataclass
class PipelineStats:
  """Counters of everything the pipeline repaired or dropped (host side, cumulative)."""
  records_read: int = 0
  corrupt_records: int = 0  # records (and file tails) skipped under skip_corrupt
  corrupt_files: list[str] = dataclasses.field(default_factory=list)
  nonfinite_states: int = 0  # agent states marked invalid for NaN/inf values
  scenarios_without_target: int = 0  # scenarios kept as scenario_valid=False rows

  def as_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def check_first_record(path: str, num_roadgraph_samples: int,
                       skip_corrupt: bool = False,
                       timing: womd_spec.Timing = womd_spec.WOMD_TIMING) -> None:
  """Fails fast, with file/key/shapes, when the first record of a shard has the wrong schema.

  Read through `RecordReader`, as the pipeline reads: a corrupt or truncated first record is
  a CorruptRecordError naming file and record, or under `skip_corrupt` left to the pipeline,
  which skips and counts it."""
  example = read_first_example(path, skip_corrupt)
  if example is not None:
    womd_spec.check_example_schema(example, num_roadgraph_samples, path, 0, timing)


def read_first_example(path: str, skip_corrupt: bool = False) -> tf.train.Example | None:
  """The first record of `path` read as the pipeline reads it (a corrupt one is a
  CorruptRecordError naming file and record; under `skip_corrupt`, None), as a tf.Example;
  None for a file without records."""
  reader = RecordReader(PipelineStats(), skip_corrupt)  # its counts are the pipeline's to keep
  for raw in itertools.islice(reader(path), 1):
    try:
      return tf.train.Example.FromString(raw)
    except message_lib.DecodeError as e:
      raise womd_spec.SchemaError(f"{path}: record 0: not a tf.Example ({e})") from None
  return None


def diagnose_schema(files: Sequence[str], num_roadgraph_samples: int,
                    timing: womd_spec.Timing = womd_spec.WOMD_TIMING) -> None:
  """Scans records one by one (slow, error path only) and raises on the first bad one."""
  for path in files:
    for index, raw in enumerate(tf.data.TFRecordDataset(path)):
      example = tf.train.Example.FromString(raw.numpy())
      womd_spec.check_example_schema(example, num_roadgraph_samples, path, index, timing)


def locate_corrupt_record(files: Sequence[str]) -> None:
  """Raises CorruptRecordError on the first record that fails its CRC or is truncated, naming
  file and record (error path only). Each file is read by tf.data first, in large batches; only
  a file that fails is read again record by record, to count where."""
  reader = RecordReader(PipelineStats(), skip_corrupt=False)
  for path in files:
    try:
      for _ in tf.data.TFRecordDataset(path).batch(256):
        pass
    except tf.errors.DataLossError:
      for _ in reader(path):
        pass


class RecordReader:
  """Reads one shard record by record in Python, naming file and record on corruption.

  The TFRecord reader cannot resynchronise after a bad CRC or a truncation, so under
  `skip_corrupt` the rest of that file is skipped, and counted, and reading goes on with the
  next file. Through Python each record costs milliseconds more than tf.data's own reader, so
  the pipeline uses this reader only under
  `skip_corrupt`; otherwise a corrupt record stops tf.data's reader and
  `locate_corrupt_record` names it.
  """

  def __init__(self, stats: PipelineStats, skip_corrupt: bool):
    self._stats = stats
    self._skip = skip_corrupt
    self._lock = threading.Lock()

  def __call__(self, path: bytes) -> Iterator[bytes]:
    path = path.decode() if isinstance(path, bytes) else path
    index = 0
    iterator = iter(tf.data.TFRecordDataset(path))
    while True:
      try:
        record = next(iterator)
      except StopIteration:
        return
      except tf.errors.DataLossError as e:
        reason = re.sub(r"\{\{.*?\}\}|\[Op:.*", "", e.message.splitlines()[0]).strip()
        message = f"{path}: record {index}: {reason}"
        if not self._skip:
          raise CorruptRecordError(message + " (set data.skip_corrupt=True to skip it)") from None
        with self._lock:
          self._stats.corrupt_records += 1
          self._stats.corrupt_files.append(message)
        tf.get_logger().warning("skipping the rest of a corrupt file: %s", message)
        return
      index += 1
      yield record.numpy()


def _count_by_headers(path: str, size: int) -> int:
  """Counts TFRecords by hopping over their length headers: 12 bytes read per record."""
  count, offset = 0, 0
  with tf.io.gfile.GFile(path, "rb") as f:
    while offset < size:
      f.seek(offset)
      header = f.read(8)
      if len(header) < 8:
        break
      # Record framing: uint64 length, uint32 length CRC, data, uint32 data CRC.
      offset += 8 + 4 + int.from_bytes(header, "little") + 4
      count += offset <= size
  return count


def file_size(path: str) -> int:
  """Bytes of a file (local or gs://)."""
  return tf.io.gfile.stat(path).length


def file_identity(path: str) -> str:
  """"path|size|mtime" (local or gs://): names a file's version in the caches built on it."""
  st = tf.io.gfile.stat(path)
  return f"{path}|{st.length}|{st.mtime_nsec}"


def count_records(files: Sequence[str]) -> int:
  """Records in `files` (raw reads, no parse), cached per file by path, size and mtime."""
  cache_path = pathlib.Path(paths.cache_dir())
  cache_file = cache_path / "record_counts.json"
  try:
    cache = json.loads(cache_file.read_text())
  except (OSError, ValueError):
    cache = {}
  total = 0
  for f in files:
    key = file_identity(f)
    if key not in cache:
      cache[key] = _count_by_headers(f, tf.io.gfile.stat(f).length)
    total += cache[key]
  try:
    cache_path.mkdir(parents=True, exist_ok=True)
    cache_file.write_text(json.dumps(cache))
  except OSError:
    pass  # a read-only home only costs a recount
  return total


def first_example(path: str) -> tf.train.Example | None:
  """The first record of `path` as a tf.Example (`read_first_example`); None for a file
  without records. Any failure (a missing or corrupt file, a record that is not a
  tf.Example) is an IOError naming the file."""
  try:
    return read_first_example(path)
  except tf.errors.OpError as e:
    raise IOError(f"{path}: cannot read its first record ({type(e).__name__}: "
                  f"{e.message.splitlines()[0] if e.message else e})") from e
  except womd_spec.SchemaError as e:
    raise IOError(str(e)) from None


def first_record_timing(path: str) -> womd_spec.Timing:
  """The timing `path`'s records were written with (WOMD's for a file without records)."""
  example = first_example(path)
  if example is None:
    return womd_spec.WOMD_TIMING
  try:
    return womd_spec.detect_timing(example)
  except womd_spec.SchemaError as e:
    raise womd_spec.SchemaError(f"{path}: record 0: {e}") from None


def read_parsed(path: str, parse_fn, batch_size: int, what: str) -> dict[str, np.ndarray]:
  """`parse_fn` (a batched tf.io.parse_example) over every record of `path`, concatenated;
  {} for a file without records. A read or parse failure is an IOError naming the file."""
  parts = collections.defaultdict(list)
  try:
    for raw in tf.data.TFRecordDataset(path).batch(batch_size).prefetch(2):
      for k, v in parse_fn(raw).items():
        parts[k].append(v.numpy())
  except tf.errors.OpError as e:
    raise IOError(f"{path}: cannot read/parse its records for {what} ({type(e).__name__}: "
                  f"{e.message.splitlines()[0] if e.message else e})") from e
  return {k: np.concatenate(v) for k, v in parts.items()}



def objects_to_predict(files: Sequence[str]) -> dict[str, list[int]]:
  """{scenario id: the `state/id` of each `tracks_to_predict` agent} over every record of
  `files` (WOMD tf.Examples), in file order: what a challenge submission must cover."""
  spec = {"scenario/id": tf.io.FixedLenFeature([], tf.string),
          "state/tracks_to_predict": tf.io.FixedLenFeature([womd_spec.NUM_AGENTS], tf.int64),
          "state/id": tf.io.FixedLenFeature([womd_spec.NUM_AGENTS], tf.float32)}
  out: dict[str, list[int]] = {}
  for path in files:
    for chunk in tf.data.TFRecordDataset(path).batch(256):
      parsed = tf.io.parse_example(chunk, spec)
      for sid, wanted, ids in zip(parsed["scenario/id"].numpy(),
                                  parsed["state/tracks_to_predict"].numpy(),
                                  parsed["state/id"].numpy()):
        out[sid.decode("utf-8")] = [int(i) for i in ids[wanted > 0]]
  return out
