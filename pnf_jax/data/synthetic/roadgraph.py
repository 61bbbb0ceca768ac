"""Roadgraph samples and traffic-light states of a map in the WOMD tf.Example layout."""

from __future__ import annotations

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import geometry as geo


def roadgraph_features(m, pose, sdc_xy: np.ndarray, cfg) -> dict:
  """`roadgraph_samples/*` arrays: every polyline resampled every cfg.roadgraph_spacing_m,
  unit directions, its own id; nearest polylines first kept when the map has more samples
  than cfg.num_roadgraph_samples (as the release truncates); padding has valid=0 and -1."""
  n_max = int(cfg.num_roadgraph_samples)
  pieces = []
  for rg_type, xy, pid in m.polylines:
    pts = geo.resample(xy, cfg.roadgraph_spacing_m) if len(xy) > 1 else xy
    d = geo.directions(pts) if len(pts) > 1 else np.array([[1.0, 0.0]])
    pieces.append((int(rg_type), int(pid), pts, d))
  # Nearest polylines first (the distance of each one's closest sample to the SDC).
  sizes = np.array([len(p[2]) for p in pieces])
  pts_all = np.concatenate([p[2] for p in pieces])
  owner = np.repeat(np.arange(len(pieces)), sizes)
  dist = np.full(len(pieces), np.inf)
  np.minimum.at(dist, owner, np.hypot(pts_all[:, 0] - sdc_xy[0], pts_all[:, 1] - sdc_xy[1]))
  order = np.argsort(dist, kind="stable")
  starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
  take = np.concatenate([np.arange(starts[i], starts[i] + sizes[i]) for i in order])[:n_max]
  k = len(take)
  p = pts_all[take]
  dd = np.concatenate([pieces[i][3] for i in order])[:k]
  xyz = np.full((n_max, 3), -1.0, np.float32)
  dirs = np.full((n_max, 3), -1.0, np.float32)
  types = np.full((n_max, 1), -1, np.int64)
  ids = np.full((n_max, 1), -1, np.int64)
  valid = np.zeros((n_max, 1), np.int64)
  c, s = np.cos(pose.theta), np.sin(pose.theta)
  xyz[:k, :2] = pose.xy(p)
  xyz[:k, 2] = pose.ground(p)
  dg = np.stack([c * dd[:, 0] - s * dd[:, 1], s * dd[:, 0] + c * dd[:, 1],
                 dd[:, 0] * pose.slope[0] + dd[:, 1] * pose.slope[1]], -1)
  dirs[:k] = dg / np.sqrt((dg * dg).sum(1, keepdims=True))
  types[:k, 0] = np.array([pc[0] for pc in pieces])[owner[take]]
  ids[:k, 0] = np.array([pc[1] for pc in pieces])[owner[take]]
  valid[:k] = 1
  return {"roadgraph_samples/xyz": xyz, "roadgraph_samples/dir": dirs,
          "roadgraph_samples/type": types, "roadgraph_samples/id": ids,
          "roadgraph_samples/valid": valid}


def traffic_light_features(m, light_states: np.ndarray, pose) -> dict:
  """`traffic_light_state/*`: one slot per light (its lane id as id), the rest invalid (-1)."""
  g, s_max = womd_spec.NUM_STEPS, womd_spec.NUM_TRAFFIC_LIGHTS
  state = np.full((g, s_max), -1, np.int64)
  valid = np.zeros((g, s_max), np.int64)
  ids = np.full((g, s_max), -1, np.int64)
  xyz = np.full((g, s_max, 3), -1.0, np.float32)
  lights = m.lights[:s_max]
  if lights:
    k = len(lights)
    state[:, :k] = light_states[:, :k]
    valid[:, :k] = 1
    ids[:, :k] = [l.lane_id for l in lights]
    local = np.stack([l.xy for l in lights])
    xyz[:, :k, :2] = pose.xy(local)[None]
    xyz[:, :k, 2] = pose.ground(local)[None]
  times = np.arange(g, dtype=np.int64) * 100_000
  out = {}
  spans = {"past": slice(0, womd_spec.NUM_PAST),
           "current": slice(womd_spec.CURRENT_INDEX, womd_spec.CURRENT_INDEX + 1),
           "future": slice(womd_spec.NUM_HISTORY, g)}
  for span, sl in spans.items():
    out[f"traffic_light_state/{span}/state"] = state[sl]
    out[f"traffic_light_state/{span}/valid"] = valid[sl]
    out[f"traffic_light_state/{span}/id"] = ids[sl]
    for j, key in enumerate("xyz"):
      out[f"traffic_light_state/{span}/{key}"] = xyz[sl, :, j]
    out[f"traffic_light_state/{span}/timestamp_micros"] = times[sl]
  return out
