"""The input pipeline's view of a built `womd_pnf` dataset (`data.tfds_dir`).

`tfds:<split>` in `data.train_files`, `eval_files` or `test_files` names a split of it. The
dataset is read through TFDS's own description of it (`tfds.builder_from_directory`: its
splits' files and example counts, its features), and its records are decoded a batch at a time
(one `parse_example`, then a `decode_raw` per field: the fields are stored as raw bytes), so the
pipeline shuffles, shards per process and resumes over these files as over raw shards.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pnf_jax.data import batch as batch_lib

COUNTERS_PART = "counters"  # the transform's counters, beside the Batch's parts
PREFIX = "tfds:"
SPLIT_KEYS = ("train_files", "eval_files", "test_files")  # config.data's splits


def split_of(files) -> str | None:
  """The split a `tfds:<split>` file spec names, or None for shards."""
  if isinstance(files, str) and files.strip().startswith(PREFIX):
    return files.strip()[len(PREFIX):]
  return None


def raw_split_keys(data_config) -> list[str]:
  """The SPLIT_KEYS set to shards (not `tfds:<split>`): the splits read, parsed and joined
  with sidecars."""
  return [k for k in SPLIT_KEYS if data_config.get(k) and not split_of(data_config[k])]


def tfds_split_keys(data_config) -> list[str]:
  """The SPLIT_KEYS set to a `tfds:<split>`."""
  return [k for k in SPLIT_KEYS if split_of(data_config.get(k))]


def _builder(tfds_dir: str):
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  try:
    return tfds.builder_from_directory(tfds_dir)
  except Exception as e:  # pylint: disable=broad-except
    raise FileNotFoundError(
        f"data.tfds_dir={tfds_dir} is not a built TFDS dataset (the folder holding "
        f"dataset_info.json, e.g. OUT/womd_pnf/demo_mllm/1.1.0): {e}") from None


def split_files(tfds_dir: str, split: str = "train") -> tuple[list[str], list[int]]:
  """(the split's record files in order, each file's example count)."""
  info = _builder(tfds_dir).info
  if split not in info.splits:
    raise ValueError(f"data.tfds_dir={tfds_dir} has no {split!r} split (it has "
                     f"{sorted(info.splits)})")
  split_info = info.splits[split]
  return [str(p) for p in split_info.filepaths], [int(n) for n in split_info.shard_lengths]


def stored_fields(layout: batch_lib.BatchLayout, training: bool = True
                  ) -> list[tuple[str, tuple[int, ...], np.dtype]]:
  """(name, per-scenario shape, dtype) of the fields read: all but the tracks when training;
  the tracks' agent axis is -1 (none in the train split, every agent in the others)."""
  spec = batch_lib.flatten(batch_lib.batch_spec(layout, 1, training=False))
  out = []
  for name, s in spec.items():
    shape = tuple(s.shape[1:])
    if name.startswith(batch_lib.EVAL_ONLY_PART + "/"):
      if training:
        continue
      shape = (-1,) + shape[1:]
    out.append((name, shape, np.dtype(s.dtype)))
  return out


def check_layout(tfds_dir: str, layout: batch_lib.BatchLayout) -> None:
  """Fails, naming the first field that differs, unless the dataset was built for `layout`."""
  features = _builder(tfds_dir).info.features
  for name, shape, dtype in stored_fields(layout):
    part, _, field = name.partition("/")
    try:
      stored = features[part][field] if field else features[part]
    except KeyError:
      stored = None
    if stored is None or tuple(stored.shape) != shape or np.dtype(stored.np_dtype) != dtype:
      found = "absent" if stored is None else f"{tuple(stored.shape)} {np.dtype(stored.np_dtype)}"
      raise ValueError(
          f"data.tfds_dir={tfds_dir} was built for another layout: {name} is {found}, the "
          f"config's is {shape} {dtype} (build the womd_pnf config of this run's data sizes, "
          "with _mllm for a +PnF run, or set config.data's sizes to the dataset's)")


def decode(serialized, layout: batch_lib.BatchLayout, training: bool = True
           ) -> tuple[dict[str, Any], dict[str, Any]]:
  """Records [B] (a tf.string tensor) -> (fields, counters), tensors [B, ...]: without the
  tracks when training."""
  # Here, not at import: the spec helpers above serve processes that never load TensorFlow
  # (the experiment suites' parent).
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  fields = stored_fields(layout, training) + [(f"{COUNTERS_PART}/{name}", shape, dtype)
                                              for name, shape, dtype in batch_lib.COUNTERS]
  parsed = tf.io.parse_example(serialized, {name: tf.io.FixedLenFeature([], tf.string)
                                            for name, _, _ in fields})
  rows = tf.shape(serialized)[0]
  out: dict[str, Any] = {}
  for name, shape, dtype in fields:
    value = tf.io.decode_raw(parsed[name], tf.as_dtype(dtype))  # [B, prod(shape)]
    if shape[:1] != (-1,):
      with tf.control_dependencies([tf.debugging.assert_equal(
          tf.shape(value)[1], math.prod(shape),
          message=f"a womd_pnf record's {name} is not of the layout's size")]):
        value = tf.identity(value)
    out[name] = tf.reshape(value, tf.concat([[rows], tf.constant(shape, tf.int32)], 0))
  counters = {k[len(COUNTERS_PART) + 1:]: out.pop(k) for k in list(out)
              if k.startswith(COUNTERS_PART + "/")}
  return out, counters
