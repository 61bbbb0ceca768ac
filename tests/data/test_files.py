"""Shard lists: one rule for paths, folders, globs and comma lists, sidecars never listed."""

import os

import numpy as np
import pytest

from pnf_jax.data import files as files_lib
from pnf_jax.data import sidecar
from tests.data.test_pipeline import shards  # pylint: disable=unused-import


def test_globs_and_directories(shards, tmp_path):  # pylint: disable=redefined-outer-name
  directory = os.path.dirname(shards[0])
  assert files_lib.list_shards(directory) == sorted(shards)
  assert files_lib.list_shards(os.path.join(directory, "train.tfrecord-0000[01]*")) == sorted(shards)[:2]
  with pytest.raises(FileNotFoundError, match="no files match"):
    files_lib.list_shards(str(tmp_path / "nothing-*"))


def test_comma_lists_keep_their_order_drop_duplicates_and_skip_what_is_not_a_shard(tmp_path):
  for name in ("b.tfrecord-0", "a.tfrecord-0", "b.tfrecord-0.hidden.jsonl", "m.json"):
    (tmp_path / name).write_bytes(b"")
  side = sidecar.sidecar_path(str(tmp_path / "a.tfrecord-0"), str(tmp_path))
  sidecar.write_shard(side, [], np.zeros((0, 128, 2), np.float32), np.zeros((0, 3), np.float32))
  b, a = str(tmp_path / "b.tfrecord-0"), str(tmp_path / "a.tfrecord-0")
  assert files_lib.list_shards(f"{b},{a},{b}") == [b, a]
  assert files_lib.list_shards(str(tmp_path)) == [a, b]  # a folder: its shards, sorted
  assert files_lib.list_shards([b, " ", a]) == [b, a]
  with pytest.raises(FileNotFoundError, match="no input files"):
    files_lib.list_shards(" , ")
  assert os.path.exists(side)
