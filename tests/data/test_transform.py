"""The agent-centric transform on the real WOMD record."""

import numpy as np
import pytest
import tensorflow as tf

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import transform, womd_spec
from tests.data import womd_records

LAYOUT = batch_lib.BatchLayout(num_agents=16, num_polylines=64, points_per_polyline=10)


@pytest.fixture(scope="module")
def parsed_and_fields(womd_fixture):
  path = womd_fixture
  raw = next(iter(tf.data.TFRecordDataset(str(path))))
  parsed = tf.io.parse_example(tf.stack([raw]), womd_spec.parsing_spec(20000))
  return {k: v.numpy() for k, v in parsed.items()}, _numpy(*transform.transform(parsed, LAYOUT))


def _numpy(fields, counters):
  """The transform's fields and its counters (as "counters/<name>") in one numpy dict."""
  counters = {f"counters/{k}": v for k, v in counters.items()}
  return {k: v.numpy() for k, v in {**fields, **counters}.items()}


def _to_global(xy, origin, heading):
  c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
  x, y = xy[..., 0:1], xy[..., 1:2]
  return np.concatenate([c * x - s * y, s * x + c * y], -1) + origin


def test_targets_are_the_tracks_to_predict(parsed_and_fields):
  parsed, f = parsed_and_fields
  ttp = np.flatnonzero(parsed["state/tracks_to_predict"][0] > 0)
  assert len(ttp) == 8
  np.testing.assert_array_equal(f["targets/slot"][0], ttp)
  assert f["targets/valid"].all() and f["scenario_valid"].all()
  np.testing.assert_array_equal(f["targets/type"][0], parsed["state/type"][0, ttp].astype(int))
  assert list(f["targets/type"][0]).count(1) == 7 and list(f["targets/type"][0]).count(3) == 1
  # Each context agent's type, as an int8 id (-1 for a padding slot); slot 0 is the target.
  assert f["agents/type"].dtype == np.int8
  np.testing.assert_array_equal(f["agents/type"][0, :, 0], f["targets/type"][0])
  slots = f["agents/slot"][0]
  want = np.where(slots >= 0, parsed["state/type"][0][np.maximum(slots, 0)], -1)
  np.testing.assert_array_equal(f["agents/type"][0], want)


def test_each_target_sits_at_its_origin_heading_plus_x(parsed_and_fields):
  _, f = parsed_and_fields
  current = f["agents/features"][0, :, 0, -1]  # [T,8]
  np.testing.assert_allclose(current[:, 0:2], 0.0, atol=1e-4)
  np.testing.assert_allclose(current[:, 2], 1.0, atol=1e-6)  # cos
  np.testing.assert_allclose(current[:, 3], 0.0, atol=1e-6)  # sin
  assert f["agents/valid"][0, :, 0, -1].all()
  np.testing.assert_array_equal(f["agents/slot"][0, :, 0], f["targets/slot"][0])


def test_future_goes_back_to_the_raw_record(parsed_and_fields):
  parsed, f = parsed_and_fields
  slots = f["targets/slot"][0]
  raw_xy = np.stack([parsed["state/future/x"][0, slots], parsed["state/future/y"][0, slots]], -1)
  raw_valid = parsed["state/future/valid"][0, slots] > 0
  np.testing.assert_array_equal(f["targets/future_valid"][0], raw_valid)
  back = _to_global(f["targets/future_xy"][0], f["targets/frame_origin"][0][:, None],
                    f["targets/frame_heading"][0][:, None])
  np.testing.assert_allclose(back[raw_valid], raw_xy[raw_valid], atol=2e-3)
  raw_heading = parsed["state/future/bbox_yaw"][0, slots]
  delta = np.angle(np.exp(1j * (f["targets/future_heading"][0] + f["targets/frame_heading"][0][:, None]
                                - raw_heading)))
  assert np.abs(delta[raw_valid]).max() < 1e-4
  np.testing.assert_allclose(f["targets/frame_origin"][0, :, 0], parsed["state/current/x"][0, slots, 0])


def test_context_agents_are_the_nearest_distinct_ones(parsed_and_fields):
  parsed, f = parsed_and_fields
  slots = f["agents/slot"][0]  # [T,A]
  hist_valid = np.concatenate([parsed["state/past/valid"], parsed["state/current/valid"]], -1)[0] > 0
  for t in range(slots.shape[0]):
    row = slots[t][slots[t] >= 0]
    assert len(set(row.tolist())) == len(row)
    assert hist_valid[row].any(axis=-1).all()
    # Distances (in the target frame, at each agent's last valid step) never decrease.
    feats, valid = f["agents/features"][0, t], f["agents/valid"][0, t]
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    d = np.hypot(feats[np.arange(len(last)), last, 0], feats[np.arange(len(last)), last, 1])
    real = slots[t] >= 0
    assert np.all(np.diff(d[real][1:]) >= -1e-3)
  assert (f["agents/features"][~f["agents/valid"]] == 0).all()


def test_roadgraph_segments_come_from_single_polylines(parsed_and_fields):
  parsed, f = parsed_and_fields
  xyz = parsed["roadgraph_samples/xyz"][0]
  ids = parsed["roadgraph_samples/id"][0, :, 0]
  rg_type = parsed["roadgraph_samples/type"][0, :, 0]
  valid = f["roadgraph/valid"][0]  # [T,P,L]
  assert valid.any(axis=-1).all()  # the real map has far more than 64 segments near each target
  # A missing point (a short segment's tail) is all zeros with type -1, which the model's
  # one-hot turns into zeros too.
  assert (~valid).any()
  assert f["roadgraph/type"].dtype == np.int8
  assert np.all(f["roadgraph/type"][0][~valid] == -1) and np.all(f["roadgraph/type"][0][valid] >= 0)
  assert np.all(f["roadgraph/features"][0][~valid] == 0.0)
  t = 3
  back = _to_global(f["roadgraph/features"][0, t, ..., 0:2], f["targets/frame_origin"][0, t],
                    f["targets/frame_heading"][0, t])
  # Each point matches a raw sample; within a segment all samples share one id and type.
  for p in range(valid.shape[1]):
    pts = back[p][valid[t, p]]
    d = np.linalg.norm(xyz[None, :, :2] - pts[:, None], axis=-1)
    assert d.min(axis=1).max() < 2e-3
    # Coincident samples of other polylines exist (lanes meet): one id must explain all points.
    candidates = [set(ids[row < 2e-3].tolist()) for row in d]
    common = set.intersection(*candidates)
    assert common
    types = f["roadgraph/type"][0, t, p, valid[t, p]]
    ok = False
    for polyline in common:  # some maps repeat a polyline under two ids: one must fit exactly
      members = np.flatnonzero(ids == polyline)
      match = members[np.linalg.norm(xyz[members, None, :2] - pts[None], axis=-1).argmin(0)]
      ok |= bool(np.all(np.diff(match) == 1) and
                 np.array_equal(types, rg_type[match]))  # consecutive, same type
    assert ok
  centroid = np.stack([np.where(valid[t], back[..., i], 0).sum(-1) / valid[t].sum(-1).clip(1)
                       for i in range(2)], -1)
  d = np.linalg.norm(centroid - f["targets/frame_origin"][0, t], axis=-1)
  assert np.all(np.diff(d) >= -1e-3)
  assert valid.sum(-1).max() <= LAYOUT.points_per_polyline


def test_traffic_lights_keep_every_valid_state(parsed_and_fields):
  parsed, f = parsed_and_fields
  raw_valid = np.concatenate([parsed["traffic_light_state/past/valid"],
                              parsed["traffic_light_state/current/valid"]], 1)[0] > 0
  for t in range(8):
    np.testing.assert_array_equal(f["traffic_lights/valid"][0, t], raw_valid)
  state = f["traffic_lights/state"][0, 0, -1]
  raw_state = parsed["traffic_light_state/current/state"][0, 0]
  np.testing.assert_array_equal(state[raw_valid[-1]], raw_state[raw_valid[-1]])
  assert raw_valid[-1].sum() == 11
  assert f["traffic_lights/state"].dtype == np.int8
  assert np.all(f["traffic_lights/state"][0][~f["traffic_lights/valid"][0]] == -1)


def test_ground_truth_and_ids_for_the_metrics(parsed_and_fields):
  parsed, f = parsed_and_fields
  assert f["tracks/trajectory"].shape == (1, 128, 91, 7)
  np.testing.assert_allclose(f["tracks/trajectory"][0, :, 10, 0], parsed["state/current/x"][0, :, 0])
  present = parsed["state/type"][0] > 0
  np.testing.assert_array_equal(f["tracks/object_id"][0][present], parsed["state/id"][0][present])
  assert (f["tracks/object_id"][0][~present] == -1).all()
  assert bytes(f["scenario_id"][0]).rstrip(b"\0") == parsed["scenario/id"][0]
  assert f["counters/nonfinite_states"][0] == 0


def test_every_row_of_a_batch_is_transformed_as_if_alone(womd_fixture):
  """Batched parsing must not mix rows: row r of a batch equals that record transformed alone
  (the roadgraph's segment bookkeeping runs over the flattened batch, cut after the batch's
  last valid sample)."""
  (example,) = womd_records.read_examples(womd_fixture)

  def drop_first_samples(f):  # a second, different map: the first 5000 samples invalid
    valid = f["roadgraph_samples/valid"].int64_list.value
    valid[:5000] = [0] * 5000

  def drop_last_samples(f):  # a small map (200 samples), padded at the end as WOMD pads
    valid = f["roadgraph_samples/valid"].int64_list.value
    valid[200:] = [0] * 19800

  def drop_all_samples(f):  # no map at all
    valid = f["roadgraph_samples/valid"].int64_list.value
    valid[:] = [0] * 20000
  def drop_middle_samples(f):  # gaps inside polylines: invalid samples between valid ones
    valid = f["roadgraph_samples/valid"].int64_list.value
    for start in range(3000, 9000, 997):
      valid[start:start + 3] = [0] * 3

  other = womd_records.variant(example, drop_first_samples, scenario_id="other")
  gaps = womd_records.variant(example, drop_middle_samples, scenario_id="gaps")
  small = womd_records.variant(example, drop_last_samples, scenario_id="small")
  empty = womd_records.variant(example, drop_all_samples, scenario_id="empty")
  spec = womd_spec.parsing_spec(20000)
  raws = [other.SerializeToString(), example.SerializeToString(), small.SerializeToString(),
          empty.SerializeToString(), gaps.SerializeToString()]
  def run(records):
    parsed = tf.io.parse_example(tf.constant(records), spec)
    return _numpy(*transform.transform(parsed, LAYOUT))
  together = run(raws + raws[:1])
  for row, raw in enumerate(raws + raws[:1]):
    alone = run([raw])
    for key, value in alone.items():
      np.testing.assert_array_equal(together[key][row], value[0], err_msg=f"row {row}: {key}")
  assert not np.array_equal(together["roadgraph/features"][0], together["roadgraph/features"][1])
  # The small map has fewer segments than a target's 64 slots: every sample reaches each target.
  small_targets = together["targets/valid"][2]
  assert small_targets.any()
  np.testing.assert_array_equal(together["roadgraph/valid"][2][small_targets].sum((1, 2)), 200)
  assert not together["roadgraph/valid"][3].any()
  # The gaps cut polylines into other segments.
  assert not np.array_equal(together["roadgraph/features"][4], together["roadgraph/features"][1])
  # Small maps alone or together, cut at their own last valid sample: the same rows.
  small_rows = run(raws[2:4])
  for key, value in small_rows.items():
    np.testing.assert_array_equal(together[key][2:4], value, err_msg=key)
