"""MLLM sidecar shards: one TFRecord of multi-hots per input WOMD shard, same record order.

Naming: the sidecar of `.../training.tfrecord-00000-of-01000` is
`<sidecar_dir>/mllm-training.tfrecord-00000-of-01000`. The prefix keeps a glob over the input
shards from picking up sidecars should both share a folder (use a folder of its own anyway:
one per backend/model/latency variant). `<sidecar_dir>/mllm_manifest.json` records how the
sidecars were made (backend, model, simulated or not, latency k, vocab and prompt versions,
defect totals), so whatever consumes them can label results, e.g. as simulated.

Record: `scenario/id` (bytes, checked against the input record at join time),
`mllm/agent_multihot` float [128, D_a], `mllm/scene_multihot` float [D_s]; agents and scenes
never asked are all zeros.
"""

from __future__ import annotations

import json
import os
from typing import Any, Sequence

import numpy as np
import tensorflow as tf

from pnf_jax.data import example_wire, womd_spec
from pnf_jax.mllm import vocab

SIDECAR_PREFIX = "mllm-"
MANIFEST_NAME = "mllm_manifest.json"
KEY_ID, KEY_AGENT, KEY_SCENE = "scenario/id", "mllm/agent_multihot", "mllm/scene_multihot"


class SidecarMismatch(ValueError):
  """A sidecar does not line up with its input shard (other records, order or layout)."""


def sidecar_path(shard_path: str, sidecar_dir: str) -> str:
  """The sidecar file of one input shard."""
  return os.path.join(sidecar_dir, SIDECAR_PREFIX + os.path.basename(shard_path))


def sidecar_parsing_spec() -> dict[str, tf.io.FixedLenFeature]:
  """`tf.io.parse_example` spec of a sidecar record."""
  return {
      KEY_ID: tf.io.FixedLenFeature([], tf.string),
      KEY_AGENT: tf.io.FixedLenFeature([womd_spec.NUM_AGENTS, vocab.AGENT_MULTIHOT_DIM],
                                       tf.float32),
      KEY_SCENE: tf.io.FixedLenFeature([vocab.SCENE_MULTIHOT_DIM], tf.float32),
  }


def serialize_record(scenario_id: str, agent_multihot: np.ndarray,
                     scene_multihot: np.ndarray) -> bytes:
  """One sidecar record (a tf.train.Example); agent_multihot [128, D_a], scene [D_s].

  Encoded by `pnf_jax.data.example_wire` (~50x faster than building tf.train.Example messages
  for 7,808 floats a record); tests/mllm/test_sidecar.py checks it against protobuf.
  """
  agent = np.asarray(agent_multihot, np.float32)
  scene = np.asarray(scene_multihot, np.float32)
  if agent.shape != (womd_spec.NUM_AGENTS, vocab.AGENT_MULTIHOT_DIM):
    raise ValueError(f"agent_multihot: expected {(womd_spec.NUM_AGENTS, vocab.AGENT_MULTIHOT_DIM)}"
                     f", found {agent.shape}")
  if scene.shape != (vocab.SCENE_MULTIHOT_DIM,):
    raise ValueError(f"scene_multihot: expected {(vocab.SCENE_MULTIHOT_DIM,)}, found {scene.shape}")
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


def read_shard(path: str, batch_size: int = 256) -> tuple[list[str], np.ndarray, np.ndarray]:
  """(scenario ids, agent multi-hots [R,128,D_a], scene multi-hots [R,D_s]) of a sidecar."""
  ds = tf.data.TFRecordDataset(path).batch(batch_size).map(
      lambda x: tf.io.parse_example(x, sidecar_parsing_spec()))
  ids, agents, scenes = [], [], []
  for b in ds.as_numpy_iterator():
    ids += [s.decode() for s in b[KEY_ID]]
    agents.append(b[KEY_AGENT])
    scenes.append(b[KEY_SCENE])
  if not ids:
    return [], np.zeros((0, womd_spec.NUM_AGENTS, vocab.AGENT_MULTIHOT_DIM), np.float32), \
        np.zeros((0, vocab.SCENE_MULTIHOT_DIM), np.float32)
  return ids, np.concatenate(agents), np.concatenate(scenes)


def check_aligned(shard_ids: Sequence[str], sidecar_ids: Sequence[str], sidecar: str) -> None:
  """Raises SidecarMismatch unless the two id lists are equal (same records, same order)."""
  if list(shard_ids) == list(sidecar_ids):
    return
  if len(shard_ids) != len(sidecar_ids):
    raise SidecarMismatch(f"{sidecar}: {len(sidecar_ids)} records, its shard has "
                          f"{len(shard_ids)}; re-run tools/annotate.py for this shard")
  i = next(i for i, (a, b) in enumerate(zip(shard_ids, sidecar_ids)) if a != b)
  raise SidecarMismatch(f"{sidecar}: record {i} is scenario {sidecar_ids[i]!r}, the shard has "
                        f"{shard_ids[i]!r}; sidecars must keep the shard's record order")


def write_manifest(sidecar_dir: str, info: dict[str, Any]) -> str:
  path = os.path.join(sidecar_dir, MANIFEST_NAME)
  tf.io.gfile.makedirs(sidecar_dir)
  tmp = f"{path}.tmp-{os.getpid()}"
  with tf.io.gfile.GFile(tmp, "w") as f:
    json.dump(info, f, indent=1, sort_keys=True)
  tf.io.gfile.rename(tmp, path, overwrite=True)
  return path


def read_manifest(sidecar_dir: str) -> dict[str, Any] | None:
  """The manifest of a sidecar folder, or None when there is none."""
  path = os.path.join(sidecar_dir, MANIFEST_NAME)
  if not tf.io.gfile.exists(path):
    return None
  with tf.io.gfile.GFile(path) as f:
    return json.load(f)


def check_manifest_layout(manifest: dict[str, Any]) -> None:
  """Raises SidecarMismatch when sidecars were built with another vocabulary layout."""
  want = {"vocab_version": vocab.VOCAB_VERSION, "agent_multihot_dim": vocab.AGENT_MULTIHOT_DIM,
          "scene_multihot_dim": vocab.SCENE_MULTIHOT_DIM}
  for k, v in want.items():
    if manifest.get(k) != v:
      raise SidecarMismatch(f"sidecars were built with {k}={manifest.get(k)!r}, this code uses "
                            f"{v!r}: re-run tools/annotate.py (answers come from the cache)")
