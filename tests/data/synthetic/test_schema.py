"""The synthetic records have exactly the WOMD tf.Example schema, checked against the real one."""

import numpy as np
import pytest
import tensorflow as tf

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import config, scene, writer

from .conftest import NUM_SCENARIOS


def _examples(path):
  return [tf.train.Example.FromString(r.numpy()) for r in tf.data.TFRecordDataset(path)]


def _layout(example):
  """key -> (value kind, number of values)."""
  out = {}
  for key, feat in example.features.feature.items():
    kind = feat.WhichOneof("kind")
    out[key] = (kind, len(getattr(feat, kind).value))
  return out


def test_same_keys_kinds_and_lengths_as_the_real_record(womd_fixture, synthetic_shards):
  real = _layout(_examples(str(womd_fixture))[0])
  for path in synthetic_shards:
    for ex in _examples(path):
      ours = _layout(ex)
      assert set(ours) == set(real)
      mismatched = {k: (ours[k], real[k]) for k in real if ours[k] != real[k]}
      assert not mismatched


def test_records_pass_the_spec_check_and_parse_with_tf_data(synthetic_shards):
  n = womd_spec.ROADGRAPH_SAMPLES_V1_0
  for path in synthetic_shards:
    for i, ex in enumerate(_examples(path)):
      womd_spec.check_example_schema(ex, n, path, i)
      assert womd_spec.detect_roadgraph_samples(ex) == n
  ds = tf.data.TFRecordDataset(synthetic_shards).batch(3).map(
      lambda r: tf.io.parse_example(r, womd_spec.parsing_spec(n)))
  batches = list(ds)
  assert sum(int(b["scenario/id"].shape[0]) for b in batches) == NUM_SCENARIOS


def test_fast_encoder_matches_protobuf():
  cfg = config.get_synthetic_config()
  sc = scene.sample_scenario(writer.scenario_seed("train", 3, 0), cfg, writer.scenario_id("train", 3, 0))
  ours = tf.train.Example.FromString(writer.serialize_example(sc.features, cfg.num_roadgraph_samples))
  for key, fs in womd_spec.feature_shapes(cfg.num_roadgraph_samples).items():
    feat = ours.features.feature[key]
    got = np.array(getattr(feat, feat.WhichOneof("kind")).value)
    want = np.asarray(sc.features[key]).reshape(-1)
    if fs.dtype == "string":
      assert list(got) == list(want)
    else:
      np.testing.assert_array_equal(got, want.astype(got.dtype), err_msg=key)


def test_encoder_rejects_a_wrong_length():
  cfg = config.get_synthetic_config()
  sc = scene.sample_scenario(writer.scenario_seed("train", 3, 1), cfg, writer.scenario_id("train", 3, 1))
  sc.features["state/current/x"] = sc.features["state/current/x"][:5]
  with pytest.raises(ValueError, match="state/current/x"):
    writer.serialize_example(sc.features, cfg.num_roadgraph_samples)


def test_values_look_like_the_real_record(womd_fixture, synthetic_shards):
  parse = lambda p: next(iter(tf.data.TFRecordDataset(p).batch(64).map(
      lambda r: tf.io.parse_example(r, womd_spec.parsing_spec()))))
  real = {k: v.numpy()[0] for k, v in parse(str(womd_fixture)).items()}
  for path in synthetic_shards:
    batch = {k: v.numpy() for k, v in parse(path).items()}
    for b in range(batch["scenario/id"].shape[0]):
      f = {k: v[b] for k, v in batch.items()}
      sid = f["scenario/id"]
      assert sid.startswith(b"syn") and len(sid) <= 32
      # Same time base: current step at ~1 s, 0.1 s steps; invalid states filled with -1.
      cur_real = real["state/current/timestamp_micros"][real["state/current/valid"] == 1]
      cur = f["state/current/timestamp_micros"][f["state/current/valid"] == 1]
      assert abs(np.median(cur) - np.median(cur_real)) < 2000
      invalid = f["state/past/valid"] == 0
      assert np.all(f["state/past/x"][invalid] == -1) and np.all(f["state/past/timestamp_micros"][invalid] == -1)
      assert (f["state/is_sdc"] == 1).sum() == 1
      ttp = f["state/tracks_to_predict"] == 1
      assert 1 <= ttp.sum() <= 8 and np.all(f["state/current/valid"][ttp, 0] == 1)
      types = f["state/type"]
      assert set(np.unique(types[types > 0])) <= {1.0, 2.0, 3.0}
      veh = (types == 1) & (f["state/current/valid"][:, 0] == 1)
      assert np.all((f["state/current/length"][veh] > 3.5) & (f["state/current/length"][veh] < 13.5))
      # Roadgraph: real type ids, ~1 m spacing, unit directions, per-polyline ids, padding valid=0.
      valid = f["roadgraph_samples/valid"][:, 0] == 1
      assert valid.sum() > 1000
      assert set(np.unique(f["roadgraph_samples/type"][valid, 0])) <= set(womd_spec.ROADGRAPH_TYPES)
      np.testing.assert_allclose(np.linalg.norm(f["roadgraph_samples/dir"][valid], axis=1), 1.0, atol=1e-4)
      xyz, ids = f["roadgraph_samples/xyz"][valid], f["roadgraph_samples/id"][valid, 0]
      same = ids[1:] == ids[:-1]
      step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)[same]
      assert 0.7 < np.median(step) < 1.05 and step.max() < 1.6
      runs = np.concatenate([[True], ids[1:] != ids[:-1]]).sum()
      assert runs == len(np.unique(ids)), "each polyline's samples are contiguous"
      assert np.all(f["roadgraph_samples/type"][~valid] == -1)
      # Positions in a real-looking global frame, on the map.
      assert np.abs(xyz[:, :2]).max() < 5000
      lights = f["traffic_light_state/current/valid"][0] == 1
      assert set(np.unique(f["traffic_light_state/current/state"][0][lights])) <= set(range(9))
