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
    dist = float(np.min(np.linalg.norm(pts - sdc_xy, axis=1)))
    pieces.append((dist, int(rg_type), int(pid), pts, d))
  pieces.sort(key=lambda p: p[0])
  xyz = np.full((n_max, 3), -1.0, np.float32)
  dirs = np.full((n_max, 3), -1.0, np.float32)
  types = np.full((n_max, 1), -1, np.int64)
  ids = np.full((n_max, 1), -1, np.int64)
  valid = np.zeros((n_max, 1), np.int64)
  i = 0
  c, s = np.cos(pose.theta), np.sin(pose.theta)
  for _, rg_type, pid, pts, d in pieces:
    k = min(len(pts), n_max - i)
    if k <= 0:
      break
    p, dd = pts[:k], d[:k]
    xyz[i:i + k, :2] = pose.xy(p)
    xyz[i:i + k, 2] = pose.ground(p)
    dg = np.stack([c * dd[:, 0] - s * dd[:, 1], s * dd[:, 0] + c * dd[:, 1],
                   dd[:, 0] * pose.slope[0] + dd[:, 1] * pose.slope[1]], -1)
    dirs[i:i + k] = dg / np.linalg.norm(dg, axis=1, keepdims=True)
    types[i:i + k] = rg_type
    ids[i:i + k] = pid
    valid[i:i + k] = 1
    i += k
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
