"""Small WOMD-format shards plus hidden variables for the MLLM tests.

Records hold only the keys the precompute parses (tf.io.parse_example ignores the rest of a
full record, so the reader is the same one used on real shards); the hidden variables follow
the synthetic dataset's contract (`<shard>.hidden.jsonl`, one line per record).
"""

from __future__ import annotations

import json
import random

import numpy as np
import tensorflow as tf

from pnf_jax.mllm import vocab

N = 128
ROAD_SAMPLES = 64


def _f(v):
  return tf.train.Feature(float_list=tf.train.FloatList(value=np.asarray(v, np.float32).ravel()))


def _i(v):
  return tf.train.Feature(int64_list=tf.train.Int64List(value=np.asarray(v, np.int64).ravel()))


def random_scenario(rng: np.random.Generator, sid: str, n_veh=6, n_ped=4, n_cyc=1, n_targets=3):
  """Types, tracks and targets of one scenario; slot 0 is the SDC."""
  types = np.zeros(N, np.int64)
  types[:1 + n_veh] = 1
  types[1 + n_veh:1 + n_veh + n_ped] = 2
  types[1 + n_veh + n_ped:1 + n_veh + n_ped + n_cyc] = 3
  n = 1 + n_veh + n_ped + n_cyc
  xy = np.zeros((N, 11, 2), np.float32)
  xy[:n] = rng.normal(0, 25, (n, 1, 2)) + np.linspace(0, 1, 11)[None, :, None] * rng.normal(
      0, 5, (n, 1, 2))
  valid = np.zeros((N, 11), np.int64)
  valid[:n] = 1
  valid[n - 1, :5] = 0  # the last agent appears late
  ttp = np.zeros(N, np.int64)
  ttp[rng.choice(np.arange(1, n), n_targets, replace=False)] = 1
  return {"scenario_id": sid, "type": types, "xy": xy, "valid": valid, "ttp": ttp}


def serialize(s) -> bytes:
  f = {"scenario/id": tf.train.Feature(bytes_list=tf.train.BytesList(value=[s["scenario_id"].encode()])),
       "state/type": _f(s["type"]), "state/tracks_to_predict": _i(s["ttp"]),
       "state/is_sdc": _i(np.eye(N, dtype=np.int64)[0])}
  for span, sl in (("past", slice(0, 10)), ("current", slice(10, 11))):
    steps = sl.stop - sl.start
    f[f"state/{span}/x"] = _f(s["xy"][:, sl, 0])
    f[f"state/{span}/y"] = _f(s["xy"][:, sl, 1])
    f[f"state/{span}/bbox_yaw"] = _f(np.zeros((N, steps)))
    f[f"state/{span}/speed"] = _f(np.full((N, steps), 3.0))
    f[f"state/{span}/valid"] = _i(s["valid"][:, sl])
    f[f"state/{span}/z"] = _f(np.zeros((N, steps)))
    f[f"state/{span}/length"] = _f(np.full((N, steps), 4.5))
    f[f"state/{span}/width"] = _f(np.full((N, steps), 2.0))
    f[f"state/{span}/height"] = _f(np.full((N, steps), 1.6))
    for k in ("x", "y", "z"):
      f[f"traffic_light_state/{span}/{k}"] = _f(np.zeros((steps, 16)))
    f[f"traffic_light_state/{span}/state"] = _i(np.full((steps, 16), 4))
    f[f"traffic_light_state/{span}/valid"] = _i(np.eye(16, dtype=np.int64)[0][None].repeat(steps, 0))
  # A short roadgraph (a record may hold any number of samples; the renderer reads its length):
  # one straight lane with its two edges.
  t = np.linspace(-40, 40, ROAD_SAMPLES // 4)
  lane = np.stack([t, np.zeros_like(t), np.zeros_like(t)], -1)
  xyz = np.concatenate([lane, lane + [0, 4, 0], lane - [0, 4, 0], lane + [0, 8, 0]])
  f["roadgraph_samples/xyz"] = _f(xyz)
  f["roadgraph_samples/type"] = _i(np.repeat([2, 15, 15, 7], len(t))[:, None])
  f["roadgraph_samples/id"] = _i(np.repeat([1, 2, 3, 4], len(t))[:, None])
  f["roadgraph_samples/valid"] = _i(np.ones((len(xyz), 1)))
  return tf.train.Example(features=tf.train.Features(feature=f)).SerializeToString()


def random_truth(rng: random.Random, s) -> dict:
  agents = {}
  for slot in range(N):
    t = int(s["type"][slot])
    if t == 0:
      continue
    cls = {1: "vehicle", 2: "pedestrian", 3: "cyclist"}[t]
    a = {"class": cls}
    if cls in vocab.AGENT_CLASSES:
      for q in vocab.question_set(cls).questions:
        a[q.name] = rng.choice(q.choices[:-1])
    agents[str(slot)] = a
  scene = {q.name: rng.choice(q.choices[:-1]) for q in vocab.SCENE.questions}
  return {"scenario_id": s["scenario_id"], "scene": scene, "agents": agents}


def write_dataset(root, num_shards=2, records_per_shard=3, seed=0, split="training"):
  """Writes shards and their hidden.jsonl; returns the shard paths."""
  rng, prng = np.random.default_rng(seed), random.Random(seed)
  paths = []
  for k in range(num_shards):
    path = str(root / f"{split}.tfrecord-{k:05d}-of-{num_shards:05d}")
    scenarios = [random_scenario(rng, f"s{k}_{r}") for r in range(records_per_shard)]
    with tf.io.TFRecordWriter(path) as w:
      for s in scenarios:
        w.write(serialize(s))
    with open(path + ".hidden.jsonl", "w") as f:
      for s in scenarios:
        f.write(json.dumps(random_truth(prng, s)) + "\n")
    paths.append(path)
  return paths
