"""Sidecar shards: the contract the input pipeline reads (names, spec, order, atomic write)."""

import os

import numpy as np
import pytest
import tensorflow as tf

from pnf_jax.data import sidecar
from pnf_jax.mllm import vocab


def test_path_and_spec():
  p = sidecar.sidecar_path("/data/womd/training.tfrecord-00001-of-01000", "/side")
  assert p == "/side/mllm-training.tfrecord-00001-of-01000"
  spec = sidecar.parsing_spec(*vocab.MULTIHOT_DIMS)
  assert spec["mllm/agent_multihot"].shape == [128, vocab.AGENT_MULTIHOT_DIM]
  assert spec["mllm/scene_multihot"].shape == [vocab.SCENE_MULTIHOT_DIM]


def test_write_read_parse_with_tf(tmp_path):
  rng = np.random.default_rng(0)
  agent = (rng.random((3, 128, vocab.AGENT_MULTIHOT_DIM)) < 0.1).astype(np.float32)
  scene = (rng.random((3, vocab.SCENE_MULTIHOT_DIM)) < 0.3).astype(np.float32)
  path = str(tmp_path / "mllm-x.tfrecord-00000-of-00001")
  sidecar.write_shard(path, ["a", "b", "c"], agent, scene)
  assert os.listdir(tmp_path) == [os.path.basename(path)]  # no temporary left behind
  parsed = tf.io.parse_example(list(tf.data.TFRecordDataset(path).as_numpy_iterator()),
                               sidecar.parsing_spec(*vocab.MULTIHOT_DIMS))
  np.testing.assert_array_equal(parsed["mllm/agent_multihot"].numpy(), agent)
  ids, a, s = sidecar.read_shard(path, *vocab.MULTIHOT_DIMS)
  assert ids == ["a", "b", "c"]
  np.testing.assert_array_equal(s, scene)
  with pytest.raises(ValueError, match="agent_multihot"):
    sidecar.write_shard(path, ["a"], agent[:1, :5], scene[:1])


def test_hand_encoded_record_is_a_valid_example():
  rng = np.random.default_rng(1)
  agent = rng.random((128, vocab.AGENT_MULTIHOT_DIM)).astype(np.float32)
  scene = rng.random(vocab.SCENE_MULTIHOT_DIM).astype(np.float32)
  ex = tf.train.Example.FromString(sidecar.serialize_record("scén-1", agent, scene))
  f = ex.features.feature
  assert f["scenario/id"].bytes_list.value == ["scén-1".encode()]
  np.testing.assert_array_equal(np.array(f["mllm/agent_multihot"].float_list.value), agent.ravel())
  np.testing.assert_array_equal(np.array(f["mllm/scene_multihot"].float_list.value), scene)
