"""Hidden variables: what a camera shows at the current step, and what the future then did.

Two answer sets per record, in the canonical names and words of the MLLM vocabulary:

- `agents` / `scene`: the PRESENT answers, all that a camera could show at the current step
  (index 10): signals, brake and hazard lights, vehicle type, emergency status, a pedestrian's
  gaze, occlusion, weather and light, and the scene around the agent then (its stop line and
  that light's state, a stop sign ahead, the vehicle it follows, a kerb, an emergency vehicle
  nearby). The 3-second intentions are reasoned from those cues, as a multimodal LLM would
  (turn signal -> TURN; brake lights, a red light or a stopped leader ahead -> SLOW DOWN / STOP;
  a pedestrian at a kerb facing the road -> CROSS), never measured on what later happens.
  `present_view` is the only input of that reasoning and holds steps 0..10 only.
- `agents_future_oracle` / `scene_future_oracle`: the intentions MEASURED on the simulated
  steps 11..40 (the old behaviour of the simulated MLLM), kept as the truth for measurements
  and as an explicitly named foresight (`mllm.simulated.knowledge=future_oracle`, ORACLE).

Cyclists get the vehicle intentions a bicycle has and the visibility question. Files:
`<shard>.hidden.jsonl`, one JSON object per record, in record order.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import behaviour, maps

WINDOW = 30  # 3 s at 10 Hz
HIDDEN_SUFFIX = ".hidden.jsonl"
VEHICLE_QUESTIONS = ("emergency_vehicle", "vehicle_type", "signal", "keep_forward", "slow_down",
                     "turn", "u_turn", "parked", "stop", "heavy_occlusion")
PEDESTRIAN_QUESTIONS = ("jaywalking", "micromobility", "walk_sidewalk", "cross", "turn", "stop",
                        "waiting", "low_visibility")
CYCLIST_QUESTIONS = ("keep_forward", "slow_down", "turn", "u_turn", "stop", "low_visibility")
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


def turn_signal_on(ro, meta) -> np.ndarray:
  """[N] bool, the turn signal at the current step (on over an arc-length or a time span)."""
  c = womd_spec.CURRENT_INDEX
  s_now, t_now = ro.s[:, c], c * behaviour.DT
  on = (s_now >= meta.signal_s[:, 0]) & (s_now <= meta.signal_s[:, 1])
  return on | ((t_now >= meta.signal_t[:, 0]) & (t_now <= meta.signal_t[:, 1]))


def _lights_word(hazard: bool, turn_signal: bool, brake: bool) -> str:
  """The `signal` answer: what the lights show, the most telling first."""
  if hazard:
    return "HAZARD LIGHTS"
  if turn_signal:
    return "TURN SIGNAL"
  return "BRAKE LIGHTS" if brake else "NONE"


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
  """One dict per simulated agent: class plus canonical question -> answer, the intentions
  MEASURED on the simulated future (the future oracle; also what picks the targets)."""
  c = womd_spec.CURRENT_INDEX
  n = spec.num_agents
  mo = window_motion(ro.speed, ro.heading)
  sig = turn_signal_on(ro, meta)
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
      lab.update(emergency_vehicle=_yn(spec.is_ev[a]), vehicle_type=str(meta.vehicle_type[a]),
                 signal=_lights_word(meta.hazard[a], sig[a], brake[a]))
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
      lab.update({q: _yn(veh[q][a]) for q in CYCLIST_QUESTIONS if q in veh})
      lab["low_visibility"] = _yn(occluded_fraction[a] >= 0.6 or (dark and dist[a] > 25.0))
    out.append(lab)
  return out


def scene_labels(ro, spec, m, sdc, weather, time_of_day) -> dict:
  """The future oracle's scene answers; `intersection` is YES when the SDC is in, or within
  5 s (at least 30 m) of, an intersection box at the current step, judged by where it is 1 s
  later."""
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


# -- present answers: what the simulated MLLM can know ------------------------------------

@dataclasses.dataclass
class PresentView:
  """What a camera shows at the current step c, and the tracks up to it (N agents).

  Attributes:
    agent_class, vehicle_type: [N] str.
    is_ev, parked, hazard, micromobility, looking: [N] bool, visible attributes (`looking`: a
      pedestrian facing the road).
    speed_hist, heading_hist: [N,c+1] speed and heading over steps 0..c.
    xy, velocity: [N,2] at c.
    signal_on, brake: [N] bool, turn signal and brake lights at c.
    stop_ahead: [N] metres from the vehicle's front to its lane's stop line (inf none).
    stop_light: [N] that line's light state at c (-1 none). stop_sign: [N] bool.
    kerb_ahead: [N] metres along a pedestrian's path to its kerb (nan none).
    on_crossing: [N] bool, on the road of its crossing. unmarked_crossing: [N] bool, a crossing
      with no crosswalk (jaywalking).
    leader: [N] the agent it follows at c (-1 none).
    occluded_fraction: [N] at c. sdc: int.
    weather, time_of_day, road_type: str. box_center [2], box_radius: the intersection area.
  """
  agent_class: np.ndarray
  vehicle_type: np.ndarray
  is_ev: np.ndarray
  parked: np.ndarray
  hazard: np.ndarray
  micromobility: np.ndarray
  looking: np.ndarray
  speed_hist: np.ndarray
  heading_hist: np.ndarray
  xy: np.ndarray
  velocity: np.ndarray
  signal_on: np.ndarray
  brake: np.ndarray
  stop_ahead: np.ndarray
  stop_light: np.ndarray
  stop_sign: np.ndarray
  kerb_ahead: np.ndarray
  on_crossing: np.ndarray
  unmarked_crossing: np.ndarray
  leader: np.ndarray
  occluded_fraction: np.ndarray
  sdc: int
  weather: str
  time_of_day: str
  road_type: str
  box_center: np.ndarray
  box_radius: float


def present_view(ro, spec, meta, m, sdc, occluded_fraction, *, weather,
                 time_of_day) -> PresentView:
  """The PresentView of a simulated scene: reads the rollout at steps 0..c only, and of the
  agents' specs only what the map or the agent shows (no plan, no route beyond the stop line)."""
  c = womd_spec.CURRENT_INDEX
  s_now = ro.s[:, c]
  if ro.light_states.shape[1]:
    stop_light = np.where(spec.light >= 0, ro.light_states[c][np.maximum(spec.light, 0)], -1)
  else:
    stop_light = np.full(len(s_now), -1)
  crossing = meta.crossing_s
  return PresentView(
      agent_class=meta.agent_class, vehicle_type=meta.vehicle_type, is_ev=spec.is_ev,
      parked=spec.parked, hazard=meta.hazard, micromobility=meta.micromobility,
      looking=meta.looking, speed_hist=ro.speed[:, :c + 1], heading_hist=ro.heading[:, :c + 1],
      xy=ro.xy[:, c], velocity=ro.velocity[:, c], signal_on=turn_signal_on(ro, meta),
      brake=ro.brake_light[:, c],
      stop_ahead=np.where(np.isfinite(spec.stop_s), spec.stop_s - s_now - spec.length / 2,
                          np.inf),
      stop_light=stop_light, stop_sign=spec.stop_sign, kerb_ahead=crossing[:, 0] - s_now,
      on_crossing=(s_now > crossing[:, 0] + 0.9) & (s_now < crossing[:, 1] - 0.9),
      unmarked_crossing=meta.maneuver == "jaywalk", leader=ro.leader[:, c],
      occluded_fraction=occluded_fraction, sdc=int(sdc), weather=weather,
      time_of_day=time_of_day, road_type=m.road_type, box_center=np.asarray(m.box_center),
      box_radius=float(m.box_radius))


def _heading_change(heading_hist: np.ndarray, steps: int) -> np.ndarray:
  h = np.unwrap(heading_hist, axis=1)
  return np.abs(h[:, -1] - h[:, -1 - steps])


def present_agent_answers(v: PresentView) -> list[dict]:
  """One dict per agent (class plus question -> answer), reasoned from `v` alone."""
  n = len(v.agent_class)
  speed = v.speed_hist[:, -1]
  half_second_turn = _heading_change(v.heading_hist, 5)
  turning = (half_second_turn > np.radians(8.0)) & (speed > 1.0)
  u_turning = _heading_change(v.heading_hist, 10) > np.radians(60.0)
  red = (v.stop_light >= 0) & (v.stop_light != maps.LIGHT_GO)
  # A stop line close enough to matter now: within comfortable braking distance, plus margin.
  line_close = (v.stop_ahead > -1.0) & (v.stop_ahead < np.maximum(speed ** 2 / 5.0 + 6.0, 10.0))
  line_ahead = (v.stop_ahead > -1.0) & (v.stop_ahead < 40.0)
  lead = np.maximum(v.leader, 0)
  has_lead = v.leader >= 0
  gap = np.where(has_lead, np.linalg.norm(v.xy[lead] - v.xy, axis=1), np.inf)
  lead_stopped = has_lead & (speed[lead] < 0.5) & (gap < 20.0)
  lead_slower = has_lead & (speed[lead] < 0.6 * speed) & (gap < 30.0)
  dist = np.linalg.norm(v.xy[:, None] - v.xy[None], axis=-1)
  ev_near = ((dist < 40.0) & v.is_ev[None] & ~np.eye(n, dtype=bool)).any(1)
  must_stop = (line_close & (red | v.stop_sign)) | lead_stopped | ev_near
  dark = v.time_of_day == "NIGHT" or v.weather in ("DARK", "FOGGY")
  far = np.linalg.norm(v.xy - v.xy[v.sdc], axis=1) > 25.0
  out = []
  for a in range(n):
    cls = v.agent_class[a]
    lab = {"class": cls}
    if cls in ("vehicle", "cyclist"):
      parked = bool(v.parked[a] and not v.signal_on[a])
      turn = bool(v.signal_on[a] or turning[a]) and not parked
      u_turn = bool(u_turning[a])
      stop = not parked and bool(must_stop[a] or (v.brake[a] and speed[a] < 3.0)
                                 or (v.hazard[a] and speed[a] < 1.0))
      slow = (not (parked or stop) and speed[a] > 2.0
              and bool(v.brake[a] or lead_slower[a]
                       or (line_ahead[a] and (red[a] or v.stop_sign[a]))))
      keep = speed[a] > 1.5 and not (parked or stop or slow or turn or u_turn)
      intentions = {"keep_forward": keep, "slow_down": slow, "turn": turn and not u_turn,
                    "u_turn": u_turn, "parked": parked, "stop": stop}
      if cls == "vehicle":
        lab.update(emergency_vehicle=_yn(v.is_ev[a]), vehicle_type=str(v.vehicle_type[a]),
                   signal=_lights_word(v.hazard[a], v.signal_on[a], v.brake[a]))
        lab.update({q: _yn(x) for q, x in intentions.items()})
        lab["heavy_occlusion"] = _yn(v.occluded_fraction[a] >= 0.6)
      else:
        lab.update({q: _yn(intentions[q]) for q in CYCLIST_QUESTIONS if q in intentions})
        lab["low_visibility"] = _yn(v.occluded_fraction[a] >= 0.6 or (dark and far[a]))
    else:
      has_kerb = np.isfinite(v.kerb_ahead[a])
      at_kerb = has_kerb and -0.5 < v.kerb_ahead[a] < 1.5 and speed[a] < 0.3
      nearing = has_kerb and 1.5 <= v.kerb_ahead[a] < 5.0 and speed[a] > 0.4
      on_road = bool(v.on_crossing[a])
      cross = on_road or ((at_kerb or nearing) and bool(v.looking[a]))
      lab.update(
          jaywalking=_yn(on_road and v.unmarked_crossing[a]),
          micromobility=_yn(v.micromobility[a]),
          walk_sidewalk=_yn(speed[a] > 0.4 and not cross),
          cross=_yn(cross),
          turn=_yn(speed[a] > 0.4 and half_second_turn[a] > np.radians(15.0)),
          stop=_yn(nearing and not v.looking[a]),
          waiting=_yn(speed[a] < 0.2 and not cross),
          low_visibility=_yn(v.occluded_fraction[a] >= 0.6 or (dark and far[a])))
    out.append(lab)
  return out


def present_scene_answers(v: PresentView) -> dict:
  """The scene answers from `v`: `intersection` is YES when the SDC is in the intersection
  area, or within 5 s (at least 30 m) of it and closing in on it."""
  near = False
  if v.box_radius > 0:
    offset = v.xy[v.sdc] - v.box_center
    d = float(np.linalg.norm(offset))
    closing = -float(np.dot(v.velocity[v.sdc], offset)) / max(d, 1e-6)
    reach = max(5.0 * float(v.speed_hist[v.sdc, -1]), 30.0)
    near = d < v.box_radius or (d < v.box_radius + reach and closing > 0.5)
  return {"weather": v.weather, "time_of_day": v.time_of_day, "road_type": v.road_type,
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
