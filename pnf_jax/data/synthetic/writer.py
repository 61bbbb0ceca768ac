"""Serialising scenarios as WOMD tf.Example records and writing sharded datasets.

The tf.Example wire format is written directly from numpy (packed float/int64 lists), which is
an order of magnitude faster than building `tf.train.Example` protos for 300k values; a test
checks that `tf.io.parse_example` reads it back exactly. Shards are named
`{split}.tfrecord-XXXXX-of-YYYYY`, each with `<shard>.hidden.jsonl` beside it.
"""

from __future__ import annotations

import multiprocessing
import os
from typing import Callable, Iterator, Optional

import ml_collections
import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import hidden as hidden_lib

SPLIT_CODES = {"train": 0, "validation": 1, "testing": 2}
_SHORT = {"train": "tr", "validation": "va", "testing": "te"}


def _varint(n: int) -> bytes:
  out = bytearray()
  while True:
    b = n & 0x7F
    n >>= 7
    if n:
      out.append(b | 0x80)
    else:
      out.append(b)
      return bytes(out)


def _varints_general(u: np.ndarray) -> bytes:
  nbytes = np.ones(u.shape, np.int64)
  for k in range(1, 10):
    nbytes += u >= np.uint64(1 << (7 * k))
  ends = np.cumsum(nbytes)
  out = np.empty(int(ends[-1]) if u.size else 0, np.uint8)
  starts = ends - nbytes
  for k in range(10):
    sel = np.flatnonzero(nbytes > k)
    if sel.size == 0:
      break
    byte = (u[sel] >> np.uint64(7 * k)) & np.uint64(0x7F)
    more = nbytes[sel] > k + 1
    out[starts[sel] + k] = byte.astype(np.uint8) | (more.astype(np.uint8) << 7)
  return out.tobytes()


# Encodings of -1..16383 (ids, types, flags, padding), padded to 10 bytes, and their lengths.
_LUT_VALUES = np.arange(-1, 1 << 14, dtype=np.int64)
_LUT_LEN = np.where(_LUT_VALUES < 0, 10, np.where(_LUT_VALUES < 128, 1, 2))
_LUT = np.zeros((len(_LUT_VALUES), 10), np.uint8)
_LUT[_LUT_LEN == 10] = np.frombuffer(b"\xff" * 9 + b"\x01", np.uint8)
_small = _LUT_LEN == 1
_LUT[_small, 0] = _LUT_VALUES[_small]
_two = _LUT_LEN == 2
_LUT[_two, 0] = (_LUT_VALUES[_two] & 0x7F) | 0x80
_LUT[_two, 1] = _LUT_VALUES[_two] >> 7
_LUT_MASK = np.arange(10)[None, :] < _LUT_LEN[:, None]


def _varints(values: np.ndarray) -> bytes:
  """Protobuf varints of int64 values (negative numbers take 10 bytes, as in protobuf)."""
  v = np.ascontiguousarray(values, dtype=np.int64).reshape(-1)
  if v.size == 0:
    return b""
  lo, hi = v.min(), v.max()
  if lo >= 0 and hi < 128:  # one byte each
    return v.astype(np.uint8).tobytes()
  if lo >= -1 and hi < (1 << 14):
    row = v + 1
    return _LUT[row][_LUT_MASK[row]].tobytes()
  return _varints_general(v.view(np.uint64))


def _len_field(tag: int, payload: bytes) -> bytes:
  return bytes([tag]) + _varint(len(payload)) + payload


def _feature(values: np.ndarray, dtype) -> bytes:
  if dtype == "float32":
    return _len_field(0x12, _len_field(0x0A, np.asarray(values, "<f4").tobytes()))
  if dtype == "int64":
    return _len_field(0x1A, _len_field(0x0A, _varints(values)))
  return _len_field(0x0A, b"".join(_len_field(0x0A, bytes(v)) for v in values))


def serialize_example(features: dict, num_roadgraph_samples: int) -> bytes:
  """A tf.Example with exactly the keys, lengths and dtypes of `womd_spec.feature_shapes`.

  Raises ValueError naming the key when an array has the wrong number of values.
  """
  entries = []
  for key, fs in womd_spec.feature_shapes(num_roadgraph_samples).items():
    if key not in features:
      raise ValueError(f"missing feature {key!r}")
    arr = np.asarray(features[key])
    want = max(fs.size, 1)
    if arr.size != want:
      raise ValueError(f"feature {key!r}: expected {want} values, found {arr.size}")
    feat = _feature(arr.reshape(-1), fs.dtype)
    k = key.encode()
    entries.append(_len_field(0x0A, _len_field(0x0A, k) + _len_field(0x12, feat)))
  return _len_field(0x0A, b"".join(entries))


def scenario_id(split: str, seed: int, index: int) -> str:
  sid = f"syn-{_SHORT[split]}-{seed}-{index:07d}"
  if len(sid.encode()) > 32:
    raise ValueError(f"scenario id {sid!r} exceeds 32 bytes: use a smaller --seed")
  return sid


def scenario_seed(split: str, seed: int, index: int) -> np.random.SeedSequence:
  """Seeds of different splits never coincide: the split is part of the spawn key."""
  if split not in SPLIT_CODES:
    raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLIT_CODES)}")
  return np.random.SeedSequence(entropy=int(seed), spawn_key=(SPLIT_CODES[split], int(index)))


def shard_name(split: str, shard: int, num_shards: int) -> str:
  return f"{split}.tfrecord-{shard:05d}-of-{num_shards:05d}"


# Worker state (set once per process by _init_worker).
_CFG: Optional[ml_collections.ConfigDict] = None


def _init_worker(cfg_dict: dict) -> None:
  global _CFG
  _CFG = ml_collections.ConfigDict(cfg_dict)


def _generate_one(job) -> tuple[bytes, dict]:
  from pnf_jax.data.synthetic import scene  # imported in the worker
  split, seed, index = job
  sc = scene.sample_scenario(scenario_seed(split, seed, index), _CFG,
                             scenario_id(split, seed, index))
  return serialize_example(sc.features, _CFG.num_roadgraph_samples), sc.hidden


def generate_records(split: str, seed: int, indices, cfg, num_workers: int = 1) -> Iterator[tuple[bytes, dict]]:
  """(serialized tf.Example, hidden record) per index, in order, using `num_workers` processes."""
  jobs = [(split, int(seed), int(i)) for i in indices]
  if num_workers <= 1:
    _init_worker(cfg.to_dict())
    for job in jobs:
      yield _generate_one(job)
    return
  ctx = multiprocessing.get_context("spawn")  # TF in the parent is not fork-safe
  with ctx.Pool(num_workers, initializer=_init_worker, initargs=(cfg.to_dict(),)) as pool:
    yield from pool.imap(_generate_one, jobs, chunksize=2)


def write_dataset(out_dir: str, split: str, num_scenarios: int, num_shards: int, seed: int,
                  cfg, num_workers: int = 1,
                  progress: Optional[Callable[[int], None]] = None) -> list[str]:
  """Writes the shards and their hidden-variable files; returns the shard paths.

  Shard k holds scenarios [k*N/S, (k+1)*N/S). Files appear atomically (written under a
  temporary name, then renamed); a shard whose two files already exist is kept, so a killed
  run continues where it stopped.
  """
  import tensorflow as tf  # the parent only: the record framing and its CRCs

  if num_shards < 1 or num_scenarios < num_shards:
    raise ValueError(f"need 1 <= num_shards <= num_scenarios, got {num_shards} shards for "
                     f"{num_scenarios} scenarios")
  os.makedirs(out_dir, exist_ok=True)
  bounds = np.linspace(0, num_scenarios, num_shards + 1).astype(int)
  paths, todo = [], []
  for k in range(num_shards):
    path = os.path.join(out_dir, shard_name(split, k, num_shards))
    paths.append(path)
    if os.path.exists(path) and os.path.exists(hidden_lib.hidden_path(path)):
      if progress:
        progress(int(bounds[k + 1] - bounds[k]))
      continue
    todo.append(k)
  indices = [i for k in todo for i in range(bounds[k], bounds[k + 1])]
  records = generate_records(split, seed, indices, cfg, num_workers)
  for k in todo:
    path = paths[k]
    tmp = path + ".tmp"
    hidden_records = []
    with tf.io.TFRecordWriter(tmp) as w:
      for _ in range(bounds[k], bounds[k + 1]):
        data, rec = next(records)
        w.write(data)
        hidden_records.append(rec)
        if progress:
          progress(1)
    hidden_lib.write_hidden(hidden_lib.hidden_path(path), hidden_records)
    os.replace(tmp, path)
  return paths
