"""Plausibility of the generated scenes, checked on the records as a user reads them."""

import numpy as np

from pnf_jax.data.synthetic import measure, sensor

SPANS = ("past", "current", "future")
TYPE_NAMES = {1.0: "vehicle", 2.0: "pedestrian", 3.0: "cyclist"}


def _tracks(f):
  cat = lambda k: np.concatenate([f[f"state/{s}/{k}"] for s in SPANS], 1)
  return {k: cat(k) for k in ("x", "y", "bbox_yaw", "speed", "length", "width", "valid")}


def test_no_two_agents_overlap(synthetic_examples):
  for f, _ in synthetic_examples:
    tr = _tracks(f)
    rows = np.flatnonzero(f["state/type"] > 0)
    valid = tr["valid"][rows] == 1
    xy = np.stack([tr["x"][rows], tr["y"][rows]], -1).astype(np.float64)
    # Invalid states are moved far apart so that they never collide.
    far = 1e6 * (1 + np.arange(len(rows)))[:, None, None]
    xy = np.where(valid[..., None], xy, far)
    length = np.where(valid, tr["length"][rows], 0.1).max(1)
    width = np.where(valid, tr["width"][rows], 0.1).max(1)
    pairs = sensor.overlapping_pairs(xy, tr["bbox_yaw"][rows].astype(np.float64), length, width)
    assert len(pairs) == 0, f"{f['scenario/id']}: overlapping agents {rows[pairs].tolist()}"


def test_speeds_accelerations_and_yaw_rates_are_physical(synthetic_examples):
  for f, _ in synthetic_examples:
    tr = _tracks(f)
    for a in np.flatnonzero(f["state/type"] > 0):
      a_lo, a_hi, v_hi, w_hi = sensor.LIMITS[TYPE_NAMES[float(f["state/type"][a])]]
      ok = tr["valid"][a] == 1
      both = ok[1:] & ok[:-1]
      speed = tr["speed"][a]
      accel = np.diff(speed) / 0.1
      yaw = np.angle(np.exp(1j * np.diff(tr["bbox_yaw"][a].astype(np.float64)))) / 0.1
      moving = both & (speed[1:] > 0.3)
      assert speed[ok].max() <= v_hi
      assert accel[both].min(initial=0) >= a_lo - 0.05 and accel[both].max(initial=0) <= a_hi + 0.05
      assert np.abs(yaw[moving]).max(initial=0) <= w_hi + 0.05


def test_vehicles_stay_on_the_road_except_into_driveways_and_parking(synthetic_examples):
  for f, _ in synthetic_examples:
    tr = _tracks(f)
    rg_valid = f["roadgraph_samples/valid"][:, 0] == 1
    rg_type = f["roadgraph_samples/type"][:, 0]
    xyz = f["roadgraph_samples/xyz"][:, :2].astype(np.float64)
    lanes = xyz[rg_valid & np.isin(rg_type, [1, 2, 3])]
    driveways = xyz[rg_valid & (rg_type == 20)]
    for a in np.flatnonzero(f["state/type"] == 1):
      steps = np.flatnonzero(tr["valid"][a] == 1)[::5]
      p = np.stack([tr["x"][a, steps], tr["y"][a, steps]], -1).astype(np.float64)
      d_lane = np.sqrt(((p[:, None] - lanes[None]) ** 2).sum(-1)).min(1)
      slow = tr["speed"][a, steps] < 3.0
      near_driveway = (np.sqrt(((p[:, None] - driveways[None]) ** 2).sum(-1)).min(1) < 8.0
                       if len(driveways) else np.zeros(len(steps), bool))
      ok = (d_lane < 2.6) | (slow & (d_lane < 5.5)) | near_driveway
      assert ok.all(), f"{f['scenario/id']}: vehicle slot {a} {d_lane[~ok].max():.1f} m off lanes"


def test_vehicles_stop_for_red_lights(synthetic_examples):
  checked = 0
  for f, rec in synthetic_examples:
    tr = _tracks(f)
    states = np.concatenate([f[f"traffic_light_state/{s}/state"] for s in SPANS], 0)  # [91,16]
    lvalid = np.concatenate([f[f"traffic_light_state/{s}/valid"] for s in SPANS], 0) == 1
    ids = f["traffic_light_state/current/id"][0]
    lxy = np.stack([f["traffic_light_state/current/x"][0], f["traffic_light_state/current/y"][0]], -1)
    rg_id = f["roadgraph_samples/id"][:, 0]
    for k in np.flatnonzero(lvalid[10]):
      lane = np.flatnonzero(rg_id == ids[k])
      direction = f["roadgraph_samples/dir"][lane[-1], :2].astype(np.float64)
      red_long = np.zeros(91, bool)
      red = states[:, k] == 4
      red_long[15:] = red[15:] & red[:-15]  # red for 1.5 s already
      for a in np.flatnonzero(f["state/type"] == 1):
        lab = rec["agents"].get(str(a), {})
        if lab.get("emergency_vehicle") == "YES":
          continue
        rel = np.stack([tr["x"][a], tr["y"][a]], -1).astype(np.float64) - lxy[k]
        along = rel @ direction
        across = rel @ np.array([-direction[1], direction[0]])
        on_lane = (np.abs(across) < 1.6) & (np.cos(tr["bbox_yaw"][a] - np.arctan2(direction[1], direction[0])) > 0.7)
        ok = (tr["valid"][a] == 1) & on_lane
        crossing = ok[1:] & ok[:-1] & (along[:-1] < 0) & (along[1:] >= 0) & red_long[1:]
        assert not crossing.any(), f"{f['scenario/id']}: slot {a} ran the red light {ids[k]}"
        checked += ok.sum()
  assert checked > 0


def test_trajectory_mix_and_scale(synthetic_examples):
  mix = measure.trajectory_mix(synthetic_examples)
  assert mix["count"] > 80
  assert 0.05 <= mix["stationary"] <= 0.5
  assert mix["straight"] >= 0.35
  assert mix["left_turn"] + mix["right_turn"] >= 0.04
  assert mix["u_turn"] <= 0.05
  agents = [int((f["state/type"] > 0).sum()) for f, _ in synthetic_examples]
  assert np.mean(agents) >= 12
