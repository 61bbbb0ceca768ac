"""Serialising scenarios as WOMD tf.Example records and writing sharded datasets.

Records are encoded by `pnf_jax.data.example_wire` (packed numpy arrays, not protos). Shards are named
`{split}.tfrecord-XXXXX-of-YYYYY`, each with `<shard>.hidden.jsonl` beside it.
"""

from __future__ import annotations

import multiprocessing
import os
from typing import Callable, Iterator, Optional

import ml_collections
import numpy as np

from pnf_jax.data import example_wire, womd_spec
from pnf_jax.data.synthetic import hidden as hidden_lib

SPLIT_CODES = {"train": 0, "validation": 1, "testing": 2}
_SHORT = {"train": "tr", "validation": "va", "testing": "te"}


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
    entries.append((key, example_wire.encode_feature(arr.reshape(-1), fs.dtype)))
  return example_wire.encode_example(entries)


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


# Scenarios per pool task: a few simulation passes of `scene.sample_scenarios` each, so the
# per-scene work is batched and the pickling of tasks stays small.
SCENARIOS_PER_TASK = 16


def _generate_chunk(jobs) -> list[tuple[bytes, dict]]:
  from pnf_jax.data.synthetic import scene  # imported in the worker
  scenarios = scene.sample_scenarios(
      ((scenario_seed(split, seed, index), scenario_id(split, seed, index))
       for split, seed, index in jobs), _CFG)
  return [(serialize_example(sc.features, _CFG.num_roadgraph_samples), sc.hidden)
          for sc in scenarios]


def generate_records(split: str, seed: int, indices, cfg, num_workers: int = 1) -> Iterator[tuple[bytes, dict]]:
  """(serialized tf.Example, hidden record) per index, in order, using `num_workers` processes."""
  jobs = [(split, int(seed), int(i)) for i in indices]
  chunks = [jobs[i:i + SCENARIOS_PER_TASK] for i in range(0, len(jobs), SCENARIOS_PER_TASK)]
  if num_workers <= 1:
    _init_worker(cfg.to_dict())
    for chunk in chunks:
      yield from _generate_chunk(chunk)
    return
  ctx = multiprocessing.get_context("spawn")  # TF in the parent is not fork-safe
  with ctx.Pool(num_workers, initializer=_init_worker, initargs=(cfg.to_dict(),)) as pool:
    for records in pool.imap(_generate_chunk, chunks):
      yield from records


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
