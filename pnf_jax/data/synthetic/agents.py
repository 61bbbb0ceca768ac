"""Agent sampling: vehicles (with types, sizes, dynamics and hidden plans), parked cars,
pedestrians, cyclists and emergency vehicles placed on a map's routes and paths."""

from __future__ import annotations

import dataclasses

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import behaviour, geometry as geo, maps

# Vehicle types: (MLLM word, weight, length range, width range, height range, a_max range).
VEHICLE_TYPES = (
    ("SEDAN", 0.45, (4.3, 4.9), (1.78, 1.95), (1.40, 1.55), (1.5, 2.5)),
    ("SUV", 0.28, (4.6, 5.2), (1.88, 2.05), (1.65, 1.90), (1.4, 2.2)),
    ("TRUCK", 0.10, (6.0, 10.0), (2.30, 2.60), (2.80, 3.80), (0.8, 1.4)),
    ("BUS", 0.05, (10.5, 12.8), (2.50, 2.60), (3.00, 3.30), (0.7, 1.2)),
    ("OTHER", 0.12, (5.2, 6.0), (1.95, 2.10), (1.80, 2.20), (1.2, 2.0)),
)
MANEUVER_WEIGHTS = {"straight": 0.4, "left": 0.25, "right": 0.25, "uturn": 0.06,
                    "lane_change": 0.25, "driveway": 0.12}


@dataclasses.dataclass
class AgentMeta:
  """Per-agent facts that are not dynamics (N agents).

  Attributes:
    agent_class: [N] "vehicle", "pedestrian" or "cyclist".
    vehicle_type: [N] MLLM word ("" for non-vehicles).
    height: [N] box height (m).
    maneuver: [N] route manoeuvre or pedestrian path kind.
    signal_s: [N,2] arc-length span with the turn signal on (nan none).
    signal_t: [N,2] time span with the turn signal on (pull-outs; nan none).
    hazard: [N] hazard lights on; micromobility: [N].
    crossing_s: [N,2] arc-length span of a pedestrian's road crossing (nan none).
    looking: [N] a pedestrian at a kerb (or on its way there) faces the road at the current
      step, as most who are about to step off do (`cfg.kerb_look_share`): a camera sees it.
    priority: [N] higher survives an overlap (interesting agents).
    decision: [N] the near future is decided by a hidden plan that takes effect after the
      current step (turn or go straight, planned slow-down, cross or wait, pull out or stay);
      such agents are preferred as tracks_to_predict, whichever way their plan goes.
    plan: [N] which kind of decision ("" none): "junction", "driveway", "lane_change",
      "slow_down", "kerb", "pull_out".
  """
  agent_class: np.ndarray
  vehicle_type: np.ndarray
  height: np.ndarray
  maneuver: np.ndarray
  signal_s: np.ndarray
  signal_t: np.ndarray
  hazard: np.ndarray
  micromobility: np.ndarray
  crossing_s: np.ndarray
  looking: np.ndarray
  priority: np.ndarray
  decision: np.ndarray
  plan: np.ndarray

  def subset(self, keep: np.ndarray) -> "AgentMeta":
    return AgentMeta(**{f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self)})


class _Builder:
  """Accumulates agents as rows of plain values; `build` pads the paths into arrays.

  A row's `alt` holds the values of its other hidden plan (the straight route of a turner, no
  slow-down, waiting instead of crossing...); `build(counterfactual=True)` uses them, for
  measuring how much the plans move the future (measure.counterfactual_effect).
  """

  def __init__(self):
    self.rows = []

  def add(self, path, **kw):
    self.rows.append(dict(path=path, **kw))

  def build(self, counterfactual: bool = False):
    if counterfactual:
      self.rows = [{**r, **r.get("alt", {})} for r in self.rows]
    k = max(len(r["path"]) for r in self.rows)
    paths = []
    for r in self.rows:
      p = r["path"]
      if len(p) < k:
        p = geo.extend(p, (k - len(p)) * maps.PATH_SPACING + 1e-3, maps.PATH_SPACING)[:k]
      paths.append(p)
    path = np.stack(paths)
    d = np.diff(path, axis=1)
    d = np.concatenate([d, d[:, -1:]], axis=1)
    direction = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    heading = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
    curv = np.abs(np.gradient(heading, axis=1)) / maps.PATH_SPACING
    curv = np.maximum.reduce([curv, np.roll(curv, 1, 1), np.roll(curv, -1, 1)])  # smooth
    col = lambda key, default=np.nan: np.array([r.get(key, default) for r in self.rows])
    a_lat = col("a_lat")
    vlim = np.minimum(col("limit")[:, None], np.sqrt(a_lat[:, None] / np.maximum(curv, 1e-4)))
    # A cautious approach: a speed cap up to an arc length (decision vehicles at junctions).
    cap_s, cap_v = col("cap_s", -np.inf), col("cap_v", np.inf)
    along = np.arange(k) * maps.PATH_SPACING
    vlim = np.where(along[None, :] <= cap_s[:, None], np.minimum(vlim, cap_v[:, None]), vlim)
    gate = np.stack([r.get("gate", np.full((2, 2), np.nan)) for r in self.rows])
    spec = behaviour.AgentSpecs(
        path=path, path_heading=heading, path_dir=direction, path_vlim=vlim, s=col("s"), v=col("v"),
        kind=col("kind").astype(np.int64), length=col("length"), width=col("width"),
        v_des=col("v_des"), headway=col("headway"), gap_min=col("gap_min"), a_max=col("a_max"),
        b_comf=col("b_comf"), b_max=col("b_max"), jerk=col("jerk"), stop_s=col("stop_s", np.inf),
        light=col("light", -1).astype(np.int64), stop_sign=col("stop_sign", False).astype(bool),
        end_s=col("end_s", np.inf), hold_s=col("hold_s", np.inf), t_go=col("t_go", np.inf),
        gate=gate, gate_yield=col("gate_yield", False).astype(bool),
        gate_light=col("gate_light", -1).astype(np.int64), slow_t=col("slow_t", np.inf), slow_v=col("slow_v", np.inf),
        brake_t=col("brake_t", np.inf), sign_wait=col("sign_wait", 1.0),
        sign_head_start_s=col("sign_head_start_s", 0.0),
        is_ev=col("is_ev", False).astype(bool), parked=col("parked", False).astype(bool))
    meta = AgentMeta(
        agent_class=col("agent_class", "").astype(object), vehicle_type=col("vehicle_type", "").astype(object),
        height=col("height"), maneuver=col("maneuver", "straight").astype(object),
        signal_s=np.stack([r.get("signal_s", (np.nan, np.nan)) for r in self.rows]).astype(float),
        signal_t=np.stack([r.get("signal_t", (np.nan, np.nan)) for r in self.rows]).astype(float),
        hazard=col("hazard", False).astype(bool), micromobility=col("micromobility", False).astype(bool),
        crossing_s=np.stack([r.get("crossing_s", (np.nan, np.nan)) for r in self.rows]).astype(float),
        looking=col("looking", False).astype(bool),
        priority=col("priority", 0.0), decision=col("decision", False).astype(bool),
        plan=col("plan", "").astype(object))
    return spec, meta


def _vehicle_params(rng, type_row, limit, weather_factor, extra_headway):
  name, _, lr, wr, hr, ar = type_row
  heavy = name in ("TRUCK", "BUS")
  return dict(
      agent_class="vehicle", vehicle_type=name, kind=behaviour.KIND_VEHICLE,
      length=rng.uniform(*lr), width=rng.uniform(*wr), height=rng.uniform(*hr),
      a_max=rng.uniform(*ar), b_comf=rng.uniform(1.5, 2.2) if heavy else rng.uniform(1.8, 3.0),
      b_max=6.0 if heavy else 7.5, jerk=rng.uniform(1.5, 4.0),
      headway=rng.uniform(1.0, 1.8) + extra_headway, gap_min=rng.uniform(1.5, 3.0),
      v_des=limit * rng.uniform(0.85, 1.12) * weather_factor * (0.9 if heavy else 1.0),
      a_lat=(rng.uniform(1.6, 2.2) if heavy else rng.uniform(2.0, 3.2)) * weather_factor,
      limit=limit * 1.3)


def _pick_type(rng, highway: bool, allowed=None):
  rows = [r for r in VEHICLE_TYPES if allowed is None or r[0] in allowed]
  w = np.array([r[1] * (2.0 if highway and r[0] == "TRUCK" else 1.0) for r in rows])
  return rows[int(rng.choice(len(rows), p=w / w.sum()))]


def sample_agents(rng, m: maps.MapData, cfg, weather: str, time_of_day: str,
                  counterfactual: bool = False):
  """Places agents on the map; returns (AgentSpecs, AgentMeta).

  With counterfactual=True, the same agents (same random draws) with every decision agent's
  other hidden plan (see _Builder).
  """
  wf = float(cfg.weather_speed_factor[weather])
  extra_t = float(cfg.weather_extra_headway_s[weather])
  highway = m.kind == "highway"
  b = _Builder()
  lo, hi = cfg.vehicles_per_lane
  warm_t = -cfg.warmup_steps * behaviour.DT  # simulation starts here (seconds)
  t_now = womd_spec.CURRENT_INDEX * behaviour.DT  # the current step on the simulation clock
  first_light = m.light_states(np.array([warm_t]))[0] if m.lights else None
  now_light = m.light_states(np.array([t_now]))[0] if m.lights else None
  has_ev = rng.random() < cfg.emergency_vehicle_probability
  sign_decisions = 0  # decision vehicles placed at the stop signs
  for lane_id, routes in m.routes.items():
    if any(r is routes[0] for r in m.bike_routes):
      continue
    inbound = np.isfinite(routes[0].stop_s) or len(routes) > 1
    count = int(rng.integers(lo, hi + 1)) if inbound else int(rng.integers(0, 4))
    count = int(round(count * {"residential": 1.5, "highway": 1.6}.get(m.kind, 1.0)))
    if count == 0:
      continue
    limit_s = min(r.start_limit for r in routes)
    limit_s = limit_s if np.isfinite(limit_s) else 0.7 * geo.arc_length(routes[0].xy)[-1] - maps.EXTENSION_M
    limit_s = max(limit_s, 10.0)
    if np.isfinite(routes[0].stop_s):
      # At a junction, half the vehicles near the stop line (queues, manoeuvres soon).
      near = np.clip(limit_s - np.abs(rng.normal(0.0, 25.0, size=count)), 0.0, limit_s)
      positions = np.where(rng.random(count) < 0.5, near, rng.uniform(0.0, limit_s, size=count))
    else:
      # On open roads, free-flow spacing: time gaps of 1.3-3.5 s at the speed limit.
      gaps = m.speed_limit * rng.uniform(1.3, 3.5, size=count) + 6.0
      positions = limit_s - rng.uniform(0.0, 40.0) - np.concatenate([[0.0], np.cumsum(gaps[:-1])])
      positions = positions[positions >= 0.0]
    positions = np.sort(positions)[::-1]
    # The lane's decision vehicle (see _decision_vehicle) leads the vehicles behind it.
    dec = _decision_vehicle(rng, m, routes, cfg, warm_t, t_now, wf) if (
        rng.random() < cfg.decision_vehicle_probability) else None
    if dec is not None and dec["route"].stop_sign:
      # Two at most at a stop-sign junction: they go first (in turn), the others after them.
      dec = None if sign_decisions >= 2 else dec
      sign_decisions += 1
    if dec is not None:
      positions = np.concatenate([[dec["s"]], positions[positions < dec["s_dry"] - 10.0]])
    front_s, front_v = np.inf, None
    for s0 in positions:
      is_dec = dec is not None and s0 == dec["s"]
      allowed = dec["types"] if is_dec else None
      row = _vehicle_params(rng, _pick_type(rng, highway, allowed), m.speed_limit, wf, extra_t)
      if is_dec:
        if dec["at_line"]:  # standing at the stop line
          s0 = dec["route"].stop_s - row["length"] / 2 - rng.uniform(0.3, 1.2)
        if np.isfinite(front_s) and s0 > front_s - row["length"] / 2 - row["gap_min"] - 2.0:
          continue
        route, v0, other = dec["route"], dec["v"], dec["other"]
        row.update(s=s0, v=v0, stop_s=route.stop_s, light=route.light, stop_sign=route.stop_sign,
                   end_s=route.end_s, maneuver=route.maneuver, priority=1.2, decision=True,
                   plan=dec["plan"], alt=dict(path=other.xy, end_s=other.end_s,
                                              maneuver=other.maneuver), **dec["extra"])
        b.add(route.xy, **row)
        front_s, front_v = min(s0, dec["s_dry"]), v0  # the vehicles behind: as on a dry road
        continue
      if np.isfinite(front_s):
        s0 = min(s0, front_s - row["length"] / 2 - row["gap_min"] - 2.0)
        if s0 < 0:
          break
      # Route choice, U-turns and lane changes only for cars and SUVs.
      options = [r for r in routes if r.start_limit >= s0 or not np.isfinite(r.start_limit)]
      if row["vehicle_type"] not in ("SEDAN", "SUV"):
        options = [r for r in options if r.maneuver not in ("uturn", "driveway")] or options
      if not options:
        continue
      w = np.array([MANEUVER_WEIGHTS.get(r.maneuver, 0.1) for r in options])
      w = np.where([r.maneuver == "uturn" for r in options], cfg.uturn_probability, w)
      w = np.where([r.maneuver == "lane_change" for r in options], cfg.lane_change_probability, w)
      w = np.where([r.maneuver == "driveway" for r in options], cfg.driveway_turn_probability, w)
      # Turns are likelier for the vehicles near the stop line (they happen within the scene).
      near_line = np.array([np.isfinite(r.stop_s) and r.stop_s - s0 < 45.0 for r in options])
      turning = np.array([r.maneuver in ("left", "right", "uturn") for r in options])
      green = np.array([r.light < 0 or now_light[r.light] == maps.LIGHT_GO for r in options])
      w = np.where(turning, w * np.where(near_line, 1.8, 0.6) * np.where(green, 2.0, 0.6), w)
      route = options[int(rng.choice(len(options), p=w / w.sum()))]
      v0 = row["v_des"] * rng.uniform(0.6, 1.0)
      # Behind another vehicle: no faster than the car-following equilibrium for the gap.
      room = front_s - s0 - row["length"] - row["gap_min"] if np.isfinite(front_s) else np.inf
      v0 = min(v0, max(room, 0.0) / row["headway"])
      red = route.light >= 0 and first_light[route.light] != maps.LIGHT_GO
      to_line = route.stop_s - s0 - row["length"] / 2
      if (red or route.stop_sign) and to_line >= 0:  # able to stop comfortably at the line
        v0 = min(v0, np.sqrt(2 * row["b_comf"] * to_line))
      if front_v is not None:
        v0 = min(v0, front_v + 2.0)
      row.update(s=s0, v=v0, stop_s=route.stop_s, light=route.light, stop_sign=route.stop_sign,
                 end_s=route.end_s, maneuver=route.maneuver,
                 priority=1.0 if route.maneuver != "straight" else 0.5,
                 sign_wait=rng.uniform(*cfg.stop_sign_wait_s))
      if route.maneuver != "straight" and np.isfinite(route.maneuver_s[0]):
        if rng.random() > cfg.no_signal_probability:
          lead = rng.uniform(20.0, 55.0) if route.maneuver != "lane_change" else rng.uniform(8, 30)
          row["signal_s"] = (route.maneuver_s[0] - lead, route.maneuver_s[1])
      elif rng.random() < 0.015:  # and a few forget a signal on
        row["signal_s"] = (-1e9, 1e9)
      if route.maneuver in ("straight", "lane_change") and rng.random() < cfg.planned_slowdown_probability:
        row.update(_slowdown_plan(rng, row["v_des"], t_now, cfg, highway), priority=1.0,
                   decision=True)
      b.add(route.xy, **row)
      front_s, front_v = s0, v0
  # Parked cars; some pull out (turn signal first), some have hazard lights on.
  crossings = [p.crossing for p in m.ped_paths if p.crossing is not None]
  for spot, heading, route in m.parking:
    if any(_point_segment_distance(spot, c[0], c[1]) < 4.5 for c in crossings):
      continue  # no parking across a crosswalk or a jaywalking line
    row = _vehicle_params(rng, _pick_type(rng, False, ("SEDAN", "SUV", "OTHER")), m.speed_limit, wf, extra_t)
    row["length"] = min(row["length"], 5.3)
    pull = rng.random() < cfg.pull_out_probability
    row.update(s=0.0, v=0.0, parked=True, hold_s=0.0, maneuver="parked", priority=0.2)
    if pull:
      # Released after the current step, mostly within the 3 s window; some wait longer for
      # a gap. The turn signal is on from before the current step (for most drivers).
      late = rng.random() < cfg.pull_out_late_share
      soon_t = t_now + rng.uniform(*cfg.pull_out_delay_s)
      t_go = t_now + rng.uniform(3.5, 8.0) if late else soon_t
      row.update(t_go=t_go, maneuver="pull_out", priority=1.0, decision=True, plan="pull_out",
                 alt=dict(t_go=soon_t if late else np.inf),
                 gate=np.stack([spot, route.xy[min(len(route.xy) - 1, 40)]]))
      if rng.random() > cfg.no_signal_probability:
        row["signal_t"] = (t_now - rng.uniform(0.5, 3.0), t_go + 4.0)
      b.add(route.xy, **row)
    else:
      row["hazard"] = rng.random() < cfg.hazard_probability
      b.add(_stub_path(spot, heading), **row)
  # Cyclists: on bike lanes, else on the curb lane as slow vehicles.
  if rng.random() < cfg.cyclist_probability:
    routes = m.bike_routes or [r for rs in m.routes.values() for r in rs
                               if r.maneuver in ("straight", "right") and not highway]
    for _ in range(int(rng.integers(1, 3)) if routes else 0):
      route = routes[int(rng.integers(len(routes)))]
      total = geo.arc_length(route.xy)[-1] - maps.EXTENSION_M
      limit_s = route.start_limit if np.isfinite(route.start_limit) else 0.6 * total
      v_des = rng.uniform(3.5, 7.0) * wf
      b.add(route.xy, agent_class="cyclist", kind=behaviour.KIND_CYCLIST, length=rng.uniform(1.6, 1.9),
            width=rng.uniform(0.6, 0.8), height=rng.uniform(1.6, 1.9), a_max=1.0, b_comf=1.5,
            b_max=4.0, jerk=3.0, headway=1.0, gap_min=1.0, v_des=v_des, a_lat=2.0, limit=v_des,
            s=rng.uniform(0, max(limit_s, 1.0)), v=v_des * rng.uniform(0.7, 1.0), stop_s=route.stop_s,
            light=route.light, stop_sign=route.stop_sign, maneuver=route.maneuver, priority=0.9)
  # Pedestrians.
  if m.ped_paths:
    lo_p, hi_p = cfg.pedestrian_count
    scale = (0.5 if time_of_day == "NIGHT" else 1.0) * (0.6 if weather in ("RAINY", "SNOWY") else 1.0)
    count = int(rng.integers(lo_p, hi_p + 1) * scale)
    kinds = np.array([p.kind for p in m.ped_paths])
    kind_w = {"walk": 0.35, "turn": 0.15, "cross": 0.35, "jaywalk": 0.15}
    w = np.array([kind_w[k] / max((kinds == k).sum(), 1) for k in kinds])
    count = min(count, len(m.ped_paths))
    # Each path once: walkers on one path would not see each other.
    for k in rng.choice(len(m.ped_paths), size=count, replace=False, p=w / w.sum()):
      _add_pedestrian(rng, b, m, m.ped_paths[int(k)], cfg, wf, t_now)
  spec, meta = b.build(counterfactual)
  if has_ev:
    cars = np.flatnonzero((meta.agent_class == "vehicle") & ~spec.parked & (spec.v > 3.0))
    if len(cars):
      e = int(rng.choice(cars))
      spec.is_ev[e] = True
      spec.v_des[e] = m.speed_limit * rng.uniform(1.25, 1.45)
      spec.a_max[e] = 3.0
      spec.path_vlim[e] = spec.path_vlim[e] * 1.3
      spec.slow_t[e] = spec.brake_t[e] = np.inf
      meta.priority[e] = 3.0
  return spec, meta


MANOEUVRES = ("left", "right", "uturn", "driveway", "lane_change")
START_TO_TURN_S = 2.3  # from moving off at a stop line to a visible turn (about 5 m)


def _decision_vehicle(rng, m: maps.MapData, routes, cfg, warm_t: float, t_now: float, wf: float):
  """The lane's front vehicle that reaches the start of a manoeuvre (a junction's stop line, a
  driveway, a lane change) `cfg.decision_time_s` after the current step, or None.

  It turns with probability `cfg.decision_turn_share`, else goes straight; both are placed and
  timed alike, so that the 1 s history (a steady approach, or standing at the line) does not
  tell them apart: only the turn signal (on from before the current step) does. At a green
  light it approaches at a steady, cautious speed (capped up to the line, so that the history
  shows no speed change); at a red one it heads the queue and the light turns green within the
  decision time; at a stop sign it stands at the line and goes after the decision time.
  Returns dict(s, s_dry (where it would start on a dry road: the vehicles behind start behind
  that), v, route, other (the route of the other plan), plan, at_line, types, extra row fields).
  """
  manoeuvres = [r for r in routes if r.maneuver in MANOEUVRES and np.isfinite(r.maneuver_s[0])]
  straight = [r for r in routes if r.maneuver == "straight"]
  if not manoeuvres or not straight:
    return None
  w = np.array([cfg.uturn_probability if r.maneuver == "uturn" else 1.0 for r in manoeuvres])
  turn_route = manoeuvres[int(rng.choice(len(manoeuvres), p=w / w.sum()))]
  turns = rng.random() < cfg.decision_turn_share
  route, other = (turn_route, straight[0]) if turns else (straight[0], turn_route)
  t_m = rng.uniform(*cfg.decision_time_s)
  lead_t = t_now - warm_t  # seconds simulated before the current step
  start = turn_route.maneuver_s[0]  # also where the straight alternative passes
  extra, at_line, v, s = {}, False, 0.0, 0.0
  s_dry = None
  # A vehicle standing at the line moves off about START_TO_TURN_S before its turn begins.
  t_off = t_m - START_TO_TURN_S
  if np.isfinite(turn_route.stop_s) and turn_route.stop_sign:
    at_line, s = True, turn_route.stop_s - 3.0  # placed exactly once its length is known
    extra.update(sign_wait=max(lead_t + t_off, 0.5), sign_head_start_s=5.0)
  elif np.isfinite(turn_route.stop_s):
    grid = np.arange(warm_t, t_now + cfg.decision_time_s[1] + 3.0, 0.1)
    go = m.light_states(grid)[:, turn_route.light] == maps.LIGHT_GO
    t_end = t_now + t_m + 2.5
    if go[grid <= t_end].all():
      v_dry = rng.uniform(*cfg.decision_approach_speed_mps)
      v = v_dry * wf
      s, s_dry = start - v * (lead_t + t_m), start - v_dry * (lead_t + t_m)
      extra.update(cap_s=start, cap_v=v)
    else:
      # A queue head at a red light that turns green in time to move off within the decision
      # time (and stays green).
      first_go = int(np.argmax(go)) if go.any() else -1
      t_green = grid[first_go] - t_now + START_TO_TURN_S
      if (first_go <= 0 or not go[first_go:].all()
          or not cfg.decision_time_s[0] <= t_green <= cfg.decision_time_s[1]):
        return None
      at_line, s = True, turn_route.stop_s - 3.0
  else:
    # Open road: cruising to a lane change; at a steady, moderate speed towards a driveway.
    driveway = turn_route.maneuver == "driveway"
    v_dry = (rng.uniform(*cfg.decision_approach_speed_mps) if driveway
             else rng.uniform(0.85, 1.0) * m.speed_limit)
    v = v_dry * wf
    s, s_dry = start - v * (lead_t + t_m), start - v_dry * (lead_t + t_m)
    if driveway:
      extra.update(cap_s=start, cap_v=v)
  # Whether there is room is decided at dry-road speed, so that the same draws give the same
  # agents in any weather (only their speeds differ).
  if not at_line and s_dry < 5.0:
    return None
  s_dry = s if at_line else s_dry
  if turns and rng.random() > cfg.no_signal_probability:
    on = -1e9 if at_line else start - v * (t_m + rng.uniform(0.5, 4.0))  # on before the current step
    extra["signal_s"] = (on, turn_route.maneuver_s[1])
  if v > 0:
    extra["v_des"] = max(v, m.speed_limit * wf * rng.uniform(0.85, 1.05))
  types = ("SEDAN", "SUV") if turn_route.maneuver in ("uturn", "driveway") else None
  plan = "junction" if np.isfinite(turn_route.stop_s) else turn_route.maneuver
  return dict(s=float(s), s_dry=float(s_dry), v=float(v), route=route, other=other, plan=plan,
              at_line=at_line, types=types, extra=extra)


def _slowdown_plan(rng, v_des: float, t_now: float, cfg, highway: bool) -> dict:
  """A hidden brake-then-slow plan: the deceleration is commanded `cfg.slowdown_delay_s` after
  the current step, to a stop (not on highways) or to a fraction of the desired speed. For
  `cfg.slowdown_brake_cue_share` of the drivers the brake lights are on already before the
  current step (the foot on the pedal before the deceleration shows: the cue a camera sees);
  for the others they come on at or shortly before the command, after the current step."""
  slow_t = t_now + rng.uniform(*cfg.slowdown_delay_s)
  stop = rng.random() < cfg.slowdown_stop_share and not highway
  frac = 0.0 if stop else rng.uniform(*cfg.slowdown_speed_fraction)
  cue = rng.random() < cfg.slowdown_brake_cue_share
  brake_t = t_now - rng.uniform(0.1, 0.5) if cue else slow_t - rng.uniform(0.0, 0.6)
  return dict(slow_t=slow_t, slow_v=v_des * frac, brake_t=brake_t,
              jerk=rng.uniform(1.0, 2.5), plan="slow_down", alt=dict(slow_t=np.inf, brake_t=np.inf))


# Plans acting later than this after the current step are re-rolled by `reroll_future`; the
# margin keeps the simulation's steps up to the current one untouched.
FUTURE_MARGIN_S = 0.15
KERB_LATE_SHARE = 0.15  # kerb pedestrians who step off only 4-7 s after the current step


def reroll_future(spec: behaviour.AgentSpecs, meta: AgentMeta, rng, t_now: float,
                  cfg) -> behaviour.AgentSpecs:
  """The same agents with the random choices that act only after the current step drawn
  again from `rng`, and every cue they show now kept:
    - a planned slow-down: when it starts and to what speed (brake lights already on stay on;
      the plan itself stays; the driver's jerk limit acts all along and stays too);
    - a pedestrian at a kerb: whether it steps off soon, later or not at all, drawn again
      given what it shows now (facing the road or not, `cfg.kerb_look_share`);
    - a car pulling out: whether it goes soon or waits for a late gap (its signal is on
      either way).
  """
  spec = spec.subset(np.ones(spec.num_agents, bool))  # a copy
  after = t_now + FUTURE_MARGIN_S
  n = spec.num_agents
  slowing = np.isfinite(spec.slow_t) & (spec.slow_t > after) & ~spec.is_ev
  slow_t = after + rng.uniform(0.0, max(cfg.slowdown_delay_s[1] - FUTURE_MARGIN_S, 0.1), n)
  frac = rng.uniform(*cfg.slowdown_speed_fraction, n)
  brake_lead = rng.uniform(0.0, 0.6, n)
  spec.slow_t = np.where(slowing, slow_t, spec.slow_t)
  spec.slow_v = np.where(slowing & (spec.slow_v > 0), spec.v_des * frac, spec.slow_v)
  later_brake = slowing & (spec.brake_t > t_now)
  spec.brake_t = np.where(later_brake, np.maximum(spec.slow_t - brake_lead, after), spec.brake_t)
  # Kerb decisions given the gaze: Bayes over the generator's own shares.
  held = ~(spec.t_go <= after)  # still held at the margin (inf: never released)
  kerb = (meta.plan == "kerb") & held & np.isfinite(spec.hold_s)
  cross, late = cfg.pedestrian_cross_probability, KERB_LATE_SHARE
  go_look, wait_look = cfg.kerb_look_share
  look = np.where(meta.looking, go_look, 1.0 - go_look)
  other_look = np.where(meta.looking, wait_look, 1.0 - wait_look)
  p_soon = cross * look / (cross * look + (1.0 - cross) * other_look)
  p_late = (1.0 - p_soon) * late / max(1.0 - cross, 1e-9)
  u = rng.random(n)
  soon_t = t_now + np.maximum(rng.uniform(*cfg.pedestrian_cross_delay_s, n), FUTURE_MARGIN_S)
  late_t = t_now + rng.uniform(4.0, 7.0, n)
  kerb_t = np.where(u < p_soon, soon_t, np.where(u < p_soon + p_late, late_t, np.inf))
  spec.t_go = np.where(kerb, kerb_t, spec.t_go)
  pulling = (meta.plan == "pull_out") & held
  pull_t = np.where(rng.random(n) < cfg.pull_out_late_share,
                    t_now + rng.uniform(3.5, 8.0, n),
                    t_now + np.maximum(rng.uniform(*cfg.pull_out_delay_s, n), FUTURE_MARGIN_S))
  spec.t_go = np.where(pulling, pull_t, spec.t_go)
  return spec


def _point_segment_distance(p, a, b) -> float:
  ab = b - a
  t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-9), 0.0, 1.0)
  return float(np.linalg.norm(p - (a + t * ab)))


def _stub_path(spot, heading):
  """A short straight path for a car that stays in its parking spot."""
  return np.asarray(spot, float)[None] + geo.unit(heading)[None] * maps.PATH_SPACING * np.arange(12)[:, None]


def _crosswalk_light(m: maps.MapData, crossing: np.ndarray) -> int:
  """The light of the lane whose stop line is nearest a crosswalk (-1: none within 8 m)."""
  if not m.lights:
    return -1
  mid = crossing.mean(0)
  d = [np.linalg.norm(l.xy - mid) for l in m.lights]
  return int(np.argmin(d)) if min(d) < 8.0 else -1


def _add_pedestrian(rng, b: _Builder, m: maps.MapData, p: maps.PedPath, cfg, wf, t_now):
  micro = rng.random() < cfg.micromobility_probability
  v_des = (rng.uniform(2.5, 5.0) if micro else rng.uniform(0.9, 1.7)) * (0.5 + 0.5 * wf)
  # Sidewalk walkers keep to the right, so that walkers meeting head-on pass each other.
  xy = geo.offset(p.xy, -rng.uniform(0.35, 0.75)) if p.kind in ("walk", "turn") else p.xy
  total = geo.arc_length(xy)[-1]
  row = dict(agent_class="pedestrian", kind=behaviour.KIND_PEDESTRIAN, micromobility=micro,
             length=rng.uniform(0.9, 1.3) if micro else rng.uniform(0.45, 0.9),
             width=rng.uniform(0.45, 0.8), height=rng.uniform(1.5, 1.9), a_max=1.5 if micro else 1.0,
             b_comf=1.5, b_max=3.0, jerk=5.0, headway=0.5, gap_min=0.3, v_des=v_des, a_lat=3.0,
             limit=v_des, maneuver=p.kind, priority=0.8)
  if p.kind in ("cross", "jaywalk"):
    cross_len = float(np.linalg.norm(p.crossing[1] - p.crossing[0]))
    row["gate_yield"] = p.kind == "cross"  # a marked crosswalk
    row["crossing_s"] = (p.curb_s, p.curb_s + cross_len)
    mode = rng.choice(["waiting", "approaching", "crossing"], p=[0.5, 0.3, 0.2])
    u = rng.random()
    # The hidden decision: step off soon after the current step, later, or not at all (a
    # waiter keeps standing through the 3 s window either way).
    light = _crosswalk_light(m, p.crossing) if p.kind == "cross" else -1
    row["gate_light"] = light
    soon_t = t_now + rng.uniform(*cfg.pedestrian_cross_delay_s)
    if light >= 0:  # steps off during the walk phase: its first moment after soon_t
      grid = soon_t + np.arange(0.0, 3.0, 0.1)
      walk = m.light_states(grid)[:, light] == maps.LIGHT_STOP
      soon_t = float(grid[int(np.argmax(walk))]) if walk.any() else soon_t
    late_t = t_now + rng.uniform(4.0, 7.0)
    if u < cfg.pedestrian_cross_probability:
      t_go, alt_t = soon_t, np.inf
    elif u < cfg.pedestrian_cross_probability + KERB_LATE_SHARE:
      t_go, alt_t = late_t, soon_t
    else:
      t_go, alt_t = np.inf, soon_t
    kerb = dict(t_go=t_go, gate=p.crossing, priority=1.5, decision=True, plan="kerb",
                alt=dict(t_go=alt_t))
    # The visible cue of the decision: who is about to step off mostly looks at the traffic.
    go_soon, wait = cfg.kerb_look_share
    kerb["looking"] = rng.random() < (go_soon if t_go == soon_t else wait)
    if mode == "waiting":
      row.update(s=p.curb_s, v=0.0, hold_s=p.curb_s, **kerb)
    elif mode == "approaching":
      # Reaches the kerb around the current step (within 2 s either side).
      lead = max(2.0 + rng.uniform(-2.0, 2.0), 0.0) * v_des
      row.update(s=max(p.curb_s - lead, 0.0), v=v_des, hold_s=p.curb_s, **kerb)
    else:
      row.update(s=p.curb_s + rng.uniform(0.0, 0.6) * cross_len, v=v_des, looking=True)
    b.add(xy, **row)
    return
  if p.kind == "turn":
    s0 = max(p.turn_s - v_des * rng.uniform(0.5, 6.0), 0.0)
  else:
    s0 = rng.uniform(0.0, max(total - 30.0, 1.0))
  row.update(s=s0, v=v_des * rng.uniform(0.8, 1.0))
  if rng.random() < 0.15:  # stops on the sidewalk (phone, shop window) at a hidden moment
    row.update(hold_s=s0 + v_des * rng.uniform(1.5, 4.5), t_go=np.inf)
  if rng.random() < 0.08:  # standing still throughout
    row.update(v=0.0, hold_s=s0, t_go=np.inf)
  b.add(xy, **row)
