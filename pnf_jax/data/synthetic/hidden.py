"""Hidden variables: the ground truth of the MLLM questions, derived from the simulation.

Answers use the canonical names and words of the MLLM vocabulary (issue 5). The 3-second
intentions are measured on the simulated future (steps 11..40), the signals and occlusion at the
current step (index 10). Cyclists get the vehicle intention questions (no MLLM prompt asks
about them yet). Files: `<shard>.hidden.jsonl`, one JSON object per record, in record order.
"""

from __future__ import annotations

import json
import os

import numpy as np

from pnf_jax.data import womd_spec

WINDOW = 30  # 3 s at 10 Hz
HIDDEN_SUFFIX = ".hidden.jsonl"
VEHICLE_QUESTIONS = ("emergency_vehicle", "vehicle_type", "signal", "keep_forward", "slow_down",
                     "turn", "u_turn", "parked", "stop", "heavy_occlusion")
PEDESTRIAN_QUESTIONS = ("jaywalking", "micromobility", "walk_sidewalk", "cross", "turn", "stop",
                        "waiting", "low_visibility")
CYCLIST_QUESTIONS = ("keep_forward", "slow_down", "turn", "u_turn", "stop")
SCENE_QUESTIONS = ("weather", "time_of_day", "road_type", "intersection")
TURN_MIN_RAD = np.radians(35.0)
UTURN_MIN_RAD = np.radians(150.0)


def hidden_path(shard_path: str) -> str:
  return os.fspath(shard_path) + HIDDEN_SUFFIX


def _yn(x) -> str:
  return "YES" if bool(x) else "NO"


def window_motion(speed: np.ndarray, heading: np.ndarray, c: int = womd_spec.CURRENT_INDEX):
  """Motion statistics of [N,G] states over the 3 s after step c.

  Returns dict of [N] arrays: v_now, v_min, v_mean, v_end, max_turn (max |heading change|, rad).
  """
  w = slice(c, c + WINDOW + 1)
  dh = np.unwrap(heading[:, w], axis=1) - heading[:, c:c + 1]
  return {"v_now": speed[:, c], "v_min": speed[:, c + 1:c + WINDOW + 1].min(1),
          "v_mean": speed[:, w].mean(1), "v_end": speed[:, c + WINDOW],
          "max_turn": np.abs(dh).max(1), "v_max_first_s": speed[:, c:c + 11].max(1)}


def vehicle_intentions(mo: dict, parked: np.ndarray) -> dict:
  """[N] bool arrays of the vehicle 3 s intentions from window_motion stats."""
  u_turn = mo["max_turn"] > UTURN_MIN_RAD
  turn = (mo["max_turn"] > TURN_MIN_RAD) & ~u_turn
  stop = (mo["v_min"] < 0.3) & ~parked
  slow = (mo["v_now"] > 2.0) & (mo["v_min"] < 0.65 * mo["v_now"])
  keep = (mo["v_mean"] > 1.5) & (mo["max_turn"] < np.radians(20.0)) & ~slow & ~stop
  return {"keep_forward": keep, "slow_down": slow, "turn": turn, "u_turn": u_turn,
          "parked": parked, "stop": stop}


def agent_labels(ro, spec, meta, m, sdc, occluded_fraction, *, weather, time_of_day) -> list[dict]:
  """One dict per simulated agent: class plus canonical question -> answer."""
  c = womd_spec.CURRENT_INDEX
  n = spec.num_agents
  mo = window_motion(ro.speed, ro.heading)
  s_now = ro.s[:, c]
  t_now = c * 0.1
  sig = (s_now >= meta.signal_s[:, 0]) & (s_now <= meta.signal_s[:, 1])
  sig |= (t_now >= meta.signal_t[:, 0]) & (t_now <= meta.signal_t[:, 1])
  brake = ro.brake_light[:, c]
  parked_win = spec.parked & (ro.speed[:, c:c + WINDOW + 1].max(1) < 0.1)
  veh = vehicle_intentions(mo, parked_win)
  dark = time_of_day == "NIGHT" or weather in ("DARK", "FOGGY")
  dist = np.linalg.norm(ro.xy[:, c] - ro.xy[sdc, c], axis=1)
  # A pedestrian crosses when its path position enters the road crossing during the window.
  s_win = ro.s[:, c:c + WINDOW + 1]
  # The kerb point is 0.9 m before the road edge: a walker held there has not crossed.
  on_crossing = (s_win > meta.crossing_s[:, :1] + 0.9) & (s_win < meta.crossing_s[:, 1:] - 0.9)
  crossing_in_window = on_crossing.any(1)
  out = []
  for a in range(n):
    cls = meta.agent_class[a]
    lab = {"class": cls}
    if cls == "vehicle":
      if meta.hazard[a]:
        signal = "HAZARD LIGHTS"
      elif sig[a]:
        signal = "TURN SIGNAL"
      elif brake[a]:
        signal = "BRAKE LIGHTS"
      else:
        signal = "NONE"
      lab.update(emergency_vehicle=_yn(spec.is_ev[a]), vehicle_type=str(meta.vehicle_type[a]),
                 signal=signal)
      lab.update({q: _yn(veh[q][a]) for q in ("keep_forward", "slow_down", "turn", "u_turn",
                                             "parked", "stop")})
      lab["heavy_occlusion"] = _yn(occluded_fraction[a] >= 0.6)
    elif cls == "pedestrian":
      moving = mo["v_mean"][a] > 0.4
      waiting = mo["v_now"][a] < 0.2 and mo["v_max_first_s"][a] < 0.2
      lab.update(
          jaywalking=_yn(meta.maneuver[a] == "jaywalk" and (on_crossing[a].any())),
          micromobility=_yn(meta.micromobility[a]),
          walk_sidewalk=_yn(moving and not crossing_in_window[a]),
          cross=_yn(crossing_in_window[a]),
          turn=_yn(moving and mo["max_turn"][a] > np.radians(45.0)),
          stop=_yn(mo["v_now"][a] > 0.5 and mo["v_min"][a] < 0.2),
          waiting=_yn(waiting),
          low_visibility=_yn(occluded_fraction[a] >= 0.6 or (dark and dist[a] > 25.0)))
    else:
      lab.update({q: _yn(veh[q][a]) for q in CYCLIST_QUESTIONS})
    out.append(lab)
  return out


def scene_labels(ro, spec, m, sdc, weather, time_of_day) -> dict:
  """The scene answers; `intersection` is YES when the SDC is in, or within 5 s (at least
  30 m) of, an intersection box at the current step."""
  c = womd_spec.CURRENT_INDEX
  near = False
  if m.box_radius > 0:
    d = np.linalg.norm(ro.xy[sdc, c:] - m.box_center, axis=1)
    reach = max(5.0 * ro.speed[sdc, c], 30.0)
    inside_now = d[0] < m.box_radius
    approaching = (d[0] < m.box_radius + reach) and (d[min(10, len(d) - 1)] < d[0] - 0.5)
    near = bool(inside_now or approaching)
  return {"weather": weather, "time_of_day": time_of_day, "road_type": m.road_type,
          "intersection": _yn(near)}


def write_hidden(path: str, records) -> None:
  """Writes the records as JSON lines (atomically: a temporary file, then rename)."""
  tmp = path + ".tmp"
  with open(tmp, "w", encoding="utf-8") as f:
    for r in records:
      f.write(json.dumps(r, sort_keys=True, separators=(",", ":")) + "\n")
  os.replace(tmp, path)


def read_hidden(shard_path: str) -> list[dict]:
  """The hidden-variable records of a shard, in record order.

  `shard_path` is the TFRecord shard (its `.hidden.jsonl` sidecar is read) or the sidecar
  itself. Raises FileNotFoundError naming the expected file, ValueError naming the line of a
  malformed record.
  """
  path = os.fspath(shard_path)
  if not path.endswith(HIDDEN_SUFFIX):
    path = hidden_path(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"no hidden-variable file {path!r} beside the shard (generated by "
                            "tools/make_synthetic_womd.py)")
  records = []
  with open(path, encoding="utf-8") as f:
    for i, line in enumerate(f):
      if not line.strip():
        continue
      try:
        r = json.loads(line)
      except json.JSONDecodeError as e:
        raise ValueError(f"{path}: line {i + 1}: not JSON ({e})") from None
      if not isinstance(r, dict) or not {"scenario_id", "scene", "agents"} <= set(r):
        raise ValueError(f"{path}: line {i + 1}: expected keys scenario_id, scene, agents")
      records.append(r)
  return records
