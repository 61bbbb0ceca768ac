"""MLLM sidecar shards: one TFRecord of multi-hots per input shard, in the same record order.

The input pipeline joins them record for record (`pnf_jax.data.pipeline`); `pnf_jax.mllm`
writes them. Their widths (D_a, D_s) are the vocabulary's and reach this module as values.

Naming: the sidecar of `.../training.tfrecord-00000-of-01000` is
`<sidecar_dir>/mllm-training.tfrecord-00000-of-01000`. The prefix keeps a glob over the input
shards from picking up sidecars should both share a folder (use a folder of its own anyway:
one per backend/model/latency variant).

Record: `scenario/id` (bytes, checked against the input record at join time),
`mllm/agent_multihot` float [128, D_a], `mllm/scene_multihot` float [D_s]; agents and scenes
never asked are all zeros.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import tensorflow as tf

from pnf_jax.data import example_wire, womd_spec

SIDECAR_PREFIX = "mllm-"
KEY_ID, KEY_AGENT, KEY_SCENE = "scenario/id", "mllm/agent_multihot", "mllm/scene_multihot"


def sidecar_path(shard_path: str, sidecar_dir: str) -> str:
  """The sidecar file of one input shard."""
  return os.path.join(sidecar_dir, SIDECAR_PREFIX + os.path.basename(shard_path))


def is_sidecar(path: str) -> bool:
  return os.path.basename(path).startswith(SIDECAR_PREFIX)


def parsing_spec(agent_dim: int, scene_dim: int) -> dict[str, tf.io.FixedLenFeature]:
  """`tf.io.parse_example` spec of a sidecar record with multi-hots of these widths."""
  return {
      KEY_ID: tf.io.FixedLenFeature([], tf.string),
      KEY_AGENT: tf.io.FixedLenFeature([womd_spec.NUM_AGENTS, agent_dim], tf.float32),
      KEY_SCENE: tf.io.FixedLenFeature([scene_dim], tf.float32),
  }


def serialize_record(scenario_id: str, agent_multihot: np.ndarray,
                     scene_multihot: np.ndarray) -> bytes:
  """One sidecar record (a tf.train.Example); agent_multihot [128, D_a], scene [D_s].

  Encoded by `pnf_jax.data.example_wire` (building tf.train.Example messages value by value is
  far slower); tests/data/test_sidecar.py checks it against protobuf.
  """
  agent = np.asarray(agent_multihot, np.float32)
  scene = np.asarray(scene_multihot, np.float32)
  if agent.ndim != 2 or agent.shape[0] != womd_spec.NUM_AGENTS:
    raise ValueError(f"agent_multihot: expected [{womd_spec.NUM_AGENTS}, D_a], found "
                     f"{agent.shape}")
  if scene.ndim != 1:
    raise ValueError(f"scene_multihot: expected [D_s], found {scene.shape}")
  return example_wire.encode_example([
      (KEY_ID, example_wire.encode_feature([scenario_id.encode()], "string")),
      (KEY_AGENT, example_wire.encode_feature(agent.reshape(-1), "float32")),
      (KEY_SCENE, example_wire.encode_feature(scene, "float32"))])


def write_shard(path: str, scenario_ids: Sequence[str], agent_multihot: np.ndarray,
                scene_multihot: np.ndarray) -> None:
  """Writes a whole sidecar shard atomically (temporary file, then rename).

  A run killed while writing leaves no partial sidecar under `path`.
  """
  if not (len(scenario_ids) == len(agent_multihot) == len(scene_multihot)):
    raise ValueError(f"{len(scenario_ids)} ids, {len(agent_multihot)} agent rows, "
                     f"{len(scene_multihot)} scene rows")
  tf.io.gfile.makedirs(os.path.dirname(path) or ".")
  tmp = f"{path}.tmp-{os.getpid()}"
  with tf.io.TFRecordWriter(tmp) as w:
    for sid, a, s in zip(scenario_ids, agent_multihot, scene_multihot):
      w.write(serialize_record(sid, a, s))
  tf.io.gfile.rename(tmp, path, overwrite=True)


def read_shard(path: str, agent_dim: int, scene_dim: int, batch_size: int = 256
               ) -> tuple[list[str], np.ndarray, np.ndarray]:
  """(scenario ids, agent multi-hots [R,128,D_a], scene multi-hots [R,D_s]) of a sidecar."""
  spec = parsing_spec(agent_dim, scene_dim)
  ds = tf.data.TFRecordDataset(path).batch(batch_size).map(
      lambda x: tf.io.parse_example(x, spec))
  ids, agents, scenes = [], [], []
  for b in ds.as_numpy_iterator():
    ids += [s.decode() for s in b[KEY_ID]]
    agents.append(b[KEY_AGENT])
    scenes.append(b[KEY_SCENE])
  if not ids:
    return [], np.zeros((0, womd_spec.NUM_AGENTS, agent_dim), np.float32), \
        np.zeros((0, scene_dim), np.float32)
  return ids, np.concatenate(agents), np.concatenate(scenes)
