"""Helpers that write variants of the real WOMD fixture for the data tests."""

from __future__ import annotations

import pathlib
from typing import Callable

import tensorflow as tf


def read_examples(path: pathlib.Path) -> list[tf.train.Example]:
  return [tf.train.Example.FromString(r.numpy()) for r in tf.data.TFRecordDataset(str(path))]


def write_records(path: pathlib.Path, examples: list[tf.train.Example]) -> pathlib.Path:
  with tf.io.TFRecordWriter(str(path)) as writer:
    for ex in examples:
      writer.write(ex.SerializeToString())
  return path


def variant(example: tf.train.Example, edit: Callable[[dict], None],
            scenario_id: str | None = None) -> tf.train.Example:
  """A copy of `example` with `edit(features_map)` applied and optionally a new scenario id."""
  ex = tf.train.Example()
  ex.CopyFrom(example)
  edit(ex.features.feature)
  if scenario_id is not None:
    ex.features.feature["scenario/id"].bytes_list.value[:] = [scenario_id.encode()]
  return ex
