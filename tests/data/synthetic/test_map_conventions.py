"""Roadgraph orientation conventions of WOMD, checked on synthetic scenes and the real record.

Road edges (types 15 EDGE_BOUNDARY, 16 EDGE_MEDIAN) run with the drivable road on their left:
waymax's off-road metric takes the sign of cross(edge direction, point - edge point) at the
nearest edge, positive meaning on the road. Lanes (types 1-3) run in the direction of travel.
"""

import collections

import numpy as np
import pytest

from pnf_jax.data.synthetic import config, scene, writer

NUM_SCENES = 20
EDGE_TYPES = (15, 16)
LANE_TYPES = (1, 2, 3)
MOVING_MPS = 2.0


def _segments(f, types):
  """([S,2] start, [S,2] end) of the roadgraph segments between consecutive valid samples of
  one polyline (same id) of the given types."""
  rg_type = f["roadgraph_samples/type"][:, 0]
  valid = f["roadgraph_samples/valid"][:, 0] == 1
  ids = f["roadgraph_samples/id"][:, 0]
  xy = f["roadgraph_samples/xyz"][:, :2].astype(np.float64)
  ok = valid[:-1] & valid[1:] & (ids[:-1] == ids[1:]) & np.isin(rg_type[:-1], types)
  return xy[:-1][ok], xy[1:][ok]


def _vehicles(f, moving_only=False):
  """([N,2] centre, [N] heading) of the valid vehicles at the current step (index 10)."""
  ok = (f["state/type"] == 1) & (f["state/current/valid"][:, 0] == 1)
  if moving_only:
    speed = np.hypot(f["state/current/velocity_x"][:, 0], f["state/current/velocity_y"][:, 0])
    ok &= speed > MOVING_MPS
  xy = np.stack([f["state/current/x"][:, 0], f["state/current/y"][:, 0]], -1).astype(np.float64)
  return xy[ok], f["state/current/bbox_yaw"][ok, 0].astype(np.float64)


def _nearest_segment(p, a, b):
  """[N] index of the segment (a->b) nearest to each point of p."""
  d = b - a
  t = ((p[:, None] - a[None]) * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[None]
  q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * d[None]
  return ((p[:, None] - q) ** 2).sum(-1).argmin(1)


def _edge_on_left(f) -> np.ndarray:
  """[N] whether each current vehicle centre lies left of its nearest road-edge segment."""
  p, _ = _vehicles(f)
  a, b = _segments(f, EDGE_TYPES)
  if len(p) == 0 or len(a) == 0:
    return np.zeros(0, bool)
  j = _nearest_segment(p, a, b)
  d, r = b[j] - a[j], p - a[j]
  return d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0] > 0


def _lane_heading_dot(f) -> np.ndarray:
  """[N] dot product of the nearest lane segment's direction with each moving vehicle's heading."""
  p, yaw = _vehicles(f, moving_only=True)
  a, b = _segments(f, LANE_TYPES)
  if len(p) == 0 or len(a) == 0:
    return np.zeros(0)
  j = _nearest_segment(p, a, b)
  d = b[j] - a[j]
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  return d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)


@pytest.fixture(scope="module")
def synthetic_scenes():
  """(map kind, features) of a few synthetic scenarios covering every map kind."""
  cfg = config.get_synthetic_config()
  out = []
  for i in range(NUM_SCENES):
    sc = scene.sample_scenario(writer.scenario_seed("train", 11, i), cfg,
                               writer.scenario_id("train", 11, i))
    out.append((sc.hidden["map_kind"], {k: np.asarray(v) for k, v in sc.features.items()}))
  assert {k for k, _ in out} == set(cfg.map_weights)
  return out


@pytest.fixture(scope="module")
def real_features(womd_fixture):
  import tensorflow as tf

  from pnf_jax.data import womd_spec
  ds = tf.data.TFRecordDataset(str(womd_fixture)).batch(1).map(
      lambda r: tf.io.parse_example(r, womd_spec.parsing_spec()))
  return {k: v.numpy()[0] for k, v in next(iter(ds)).items()}


def test_real_record_has_the_road_left_of_its_edges_and_lanes_along_travel(real_features):
  """The conventions asserted below hold in WOMD itself (measured: 71% of the 68 vehicles
  are left of their nearest edge, the rest mostly parked off the road; the opposite convention
  would give about 29%; the median lane/heading dot product is about 1)."""
  on_left = _edge_on_left(real_features)
  dots = _lane_heading_dot(real_features)
  assert len(on_left) > 20 and len(dots) > 10
  assert on_left.mean() > 0.6
  assert np.median(dots) > 0.9


def test_synthetic_road_edges_have_the_road_on_their_left(synthetic_scenes, real_features):
  by_kind = collections.defaultdict(list)
  for kind, f in synthetic_scenes:
    by_kind[kind].append(_edge_on_left(f))
  share = {k: np.concatenate(v).mean() for k, v in by_kind.items()}
  overall = np.concatenate([np.concatenate(v) for v in by_kind.values()])
  real = _edge_on_left(real_features).mean()
  # With every edge reversed on one side of the road this was ~0.25 overall and < 0.5 for
  # each kind; now only vehicles at junction corners can be nearest to an edge's far side.
  assert overall.mean() >= 0.9 and overall.mean() >= real - 0.1, (overall.mean(), real)
  assert min(share.values()) >= 0.8, share


def test_synthetic_lanes_run_in_the_direction_of_travel(synthetic_scenes):
  dots = np.concatenate([_lane_heading_dot(f) for _, f in synthetic_scenes])
  assert len(dots) > 50
  assert dots.mean() > 0.9, dots.mean()
