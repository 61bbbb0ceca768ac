"""Procedural maps: intersections, residential streets and highways, in a local frame.

A map holds what the roadgraph is written from (lanes and feature polylines with WOMD type ids)
and what the agents use: vehicle routes (a path through lanes with its stop line, light and
manoeuvre), pedestrian paths, parking spots and a traffic-light plan. Right-hand traffic.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from pnf_jax.data.synthetic import geometry as geo

PATH_SPACING = 0.5  # metres between points of agent paths (finer than the roadgraph)
EXTENSION_M = 250.0  # agents leaving the map keep going straight on this extension

# WOMD roadgraph type ids used here.
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
BROKEN_WHITE, SOLID_WHITE, BROKEN_YELLOW = 6, 7, 9
SOLID_YELLOW, DOUBLE_YELLOW, PASSING_YELLOW = 11, 12, 13
EDGE_BOUNDARY, EDGE_MEDIAN, STOP_SIGN, CROSSWALK, SPEED_BUMP, DRIVEWAY = 15, 16, 17, 18, 19, 20

# Traffic-light states.
LIGHT_STOP, LIGHT_CAUTION, LIGHT_GO = 4, 5, 6


@dataclasses.dataclass
class Route:
  """A path an agent can follow.

  Attributes:
    xy: [K,2] path points every PATH_SPACING metres (extended beyond the map).
    maneuver: "straight", "left", "right", "uturn", "lane_change", "driveway", "pull_out".
    maneuver_s: (start, end) arc length of the manoeuvre on the path (nan when straight).
    stop_s: arc length of the stop line the agent must respect (inf when none).
    light: index of the traffic light controlling the stop line (-1 none).
    stop_sign: whether the stop line is a stop sign.
    start_lane: id of the lane where the path starts (-1 off-lane: parking spot).
    end_s: arc length where the agent must come to rest (inf: keeps driving).
  """
  xy: np.ndarray
  maneuver: str = "straight"
  maneuver_s: tuple[float, float] = (np.nan, np.nan)
  stop_s: float = np.inf
  light: int = -1
  stop_sign: bool = False
  start_lane: int = -1
  start_limit: float = np.inf  # spawn no further than this arc length
  end_s: float = np.inf


@dataclasses.dataclass
class PedPath:
  """A pedestrian path; `curb_s` is where it enters the road (inf: stays on the sidewalk).

  Attributes:
    xy: [K,2] points every PATH_SPACING metres.
    kind: "walk", "turn", "cross" (at a crosswalk) or "jaywalk".
    curb_s: arc length of the kerb where the walker may wait before entering the road.
    crossing: [2,2] endpoints of the road crossing (for the vehicle-gap check).
    turn_s: arc length of the first corner (nan: none).
  """
  xy: np.ndarray
  kind: str
  curb_s: float = np.inf
  crossing: Optional[np.ndarray] = None
  turn_s: float = np.nan


@dataclasses.dataclass
class Light:
  lane_id: int
  xy: np.ndarray
  leg: int


@dataclasses.dataclass
class MapData:
  """A procedural map in its local frame (the scene applies the global pose later).

  Attributes:
    kind: the map kind (config.map_weights key).
    road_type: SC vocabulary word (RESIDENTIAL, HIGHWAY, ...).
    polylines: list of (WOMD type id, [K,2] points) written to the roadgraph (lanes first).
    lane_centers: [M,2] all lane points (for on-road checks), lane_half_width half lane width.
    routes: start lane id -> list of vehicle Routes from that lane.
    bike_routes: routes for cyclists.
    ped_paths: pedestrian paths.
    parking: list of (xy [2], heading angle, Route or None for pulling out).
    lights: traffic lights (slot order); light_plan(t) gives their states.
    box_center, box_radius: intersection area (radius 0 when none).
    speed_limit: m/s.
  """
  kind: str
  road_type: str
  polylines: list
  lane_centers: np.ndarray
  lane_half_width: float
  routes: dict
  bike_routes: list
  ped_paths: list
  parking: list
  lights: list
  phases: Optional[np.ndarray]  # [L legs... ] per-light (green_start, green_end, cycle) rows
  box_center: np.ndarray
  box_radius: float
  speed_limit: float
  driveways: list = dataclasses.field(default_factory=list)
  extent: float = np.inf  # radius around the origin inside which the map is drawn

  def light_states(self, times: np.ndarray) -> np.ndarray:
    """[T, num_lights] int states at `times` (seconds) from the cyclic plan."""
    if not self.lights:
      return np.zeros((len(times), 0), np.int64)
    green0, green1, yellow1, cycle = (self.phases[:, i] for i in range(4))
    tt = np.mod(times[:, None], cycle[None, :])
    # Phases wrap around the cycle: shift so that green starts at 0.
    rel = np.mod(tt - green0[None, :], cycle[None, :])
    g = green1 - green0
    y = yellow1 - green1
    return np.where(rel < g, LIGHT_GO, np.where(rel < g + y, LIGHT_CAUTION, LIGHT_STOP))


def _jaywalk_line(ped_paths, rng, u, side, r, hw, walk_off):
  """A jaywalking path across a road along axis u, from the `side` sidewalk to the other."""
  curb = u * r + side * (hw + 0.9)
  far = u * r - side * (hw + 0.9)
  approach = _line(u * (r + rng.uniform(4, 15)) + side * walk_off, curb)
  onward = _line(far, u * (r - 20) - side * walk_off)
  xy = geo.concat(approach, _line(curb, far), onward)
  ped_paths.append(PedPath(xy, "jaywalk", curb_s=geo.arc_length(approach)[-1],
                           crossing=np.stack([curb, far])))


def _line(p0, p1, spacing=PATH_SPACING):
  return geo.resample(np.stack([np.asarray(p0, float), np.asarray(p1, float)]), spacing)


class _Ids:
  """Sequential polyline ids starting at a random offset (real ids look arbitrary)."""

  def __init__(self, rng):
    self.next = int(rng.integers(1, 400))

  def __call__(self):
    self.next += 1
    return self.next


# ---------------------------------------------------------------------------------------------
# Intersections.
# ---------------------------------------------------------------------------------------------


def _intersection(rng, kind: str, cfg) -> MapData:
  three = kind == "t_junction"
  signal = kind == "four_way_signal" or (three and rng.random() < 0.5)
  angles = [0.0, 0.5 * np.pi, np.pi] if three else [0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi]
  w = rng.uniform(3.3, 3.8)
  n_main = int(rng.integers(1, 3))
  n_cross = int(rng.integers(1, 3))
  lanes_of = [n_main if i % 2 == 0 else n_cross for i in range(len(angles))]
  hw = [n * w for n in lanes_of]
  box = max(hw) + rng.uniform(3.0, 6.0)
  has_crosswalk = rng.random() < (0.85 if signal else 0.6)
  stop_r = box + (4.5 if has_crosswalk else 1.0)
  leg_len = rng.uniform(100.0, 140.0)
  limit = rng.uniform(11.0, 15.5)
  ids = _Ids(rng)
  polylines, lane_pts, routes, ped_paths, lights = [], [], {}, [], []
  inbound, outbound = {}, {}  # (leg, k) -> (lane id, xy)
  u = [geo.unit(a) for a in angles]
  left = [geo.rot90(v) for v in u]
  for i in range(len(angles)):
    n = lanes_of[i]
    for k in range(n):
      off = (k + 0.5) * w
      xy_out = _line(u[i] * stop_r - left[i] * off, u[i] * leg_len - left[i] * off)
      xy_in = _line(u[i] * leg_len + left[i] * off, u[i] * stop_r + left[i] * off)
      outbound[(i, k)] = (ids(), xy_out)
      inbound[(i, k)] = (ids(), xy_in)
      polylines += [(LANE_SURFACE, xy_out, outbound[(i, k)][0]), (LANE_SURFACE, xy_in,
                                                                    inbound[(i, k)][0])]
      if signal:
        lights.append(Light(inbound[(i, k)][0], xy_in[-1], i))
    # Lines and edges of the leg.
    polylines.append((DOUBLE_YELLOW, _line(u[i] * stop_r, u[i] * leg_len, 1.0), ids()))
    for k in range(1, n):
      for sgn in (1, -1):
        polylines.append((BROKEN_WHITE, _line(u[i] * stop_r + sgn * left[i] * k * w,
                                              u[i] * leg_len + sgn * left[i] * k * w, 1.0), ids()))
    # Road edges run with the road on their left (the WOMD convention): outward on the
    # - side of the leg, inward on its + side.
    for sgn in (1, -1):
      exy = _line(u[i] * box + sgn * left[i] * hw[i], u[i] * leg_len + sgn * left[i] * hw[i], 1.0)
      polylines.append((EDGE_BOUNDARY, exy[::-1].copy() if sgn == 1 else exy, ids()))
    if has_crosswalk:
      polylines.append((CROSSWALK, geo.rectangle(u[i] * (box + 1.75), u[i], 1.75, hw[i]), ids()))
    if not signal:
      polylines.append((STOP_SIGN, (u[i] * stop_r + left[i] * (hw[i] + 0.8))[None], ids()))
  # Corners: edge arcs between neighbouring legs, a straight edge across a T's missing leg;
  # each runs from leg a's + side edge (inbound) to leg b's - side edge (outbound), the
  # junction on its left, so the edges of a map chain head to tail round the road.
  order = list(range(len(angles)))
  for a, b in zip(order, order[1:] + order[:1]):
    diff = np.mod(angles[b] - angles[a], 2 * np.pi)
    p0 = u[a] * box + left[a] * hw[a]
    p1 = u[b] * box - left[b] * hw[b]
    if abs(diff - 0.5 * np.pi) < 1e-6:
      xy = geo.connect(p0, -u[a], p1, u[b], spacing=PATH_SPACING, stretch=0.55)
    else:
      xy = _line(p0, p1)
    polylines.append((EDGE_BOUNDARY, geo.resample(xy, 1.0), ids()))
  # Vehicle routes.
  for (i, k), (lane_id, xy_in) in inbound.items():
    n = lanes_of[i]
    rs = []
    for j in range(len(angles)):
      diff = np.mod(np.degrees(angles[j] - angles[i]), 360.0)
      m_out = lanes_of[j]
      if abs(diff - 180) < 1:
        maneuver, m = "straight", min(k, m_out - 1)
      elif abs(diff - 270) < 1:
        maneuver, m = "left", 0
      elif abs(diff - 90) < 1:
        maneuver, m = "right", m_out - 1
      else:
        maneuver, m = "uturn", m_out - 1
      if n == 2 and ((k == 0 and maneuver == "right") or (k == 1 and maneuver in ("left", "uturn"))):
        continue
      if maneuver == "uturn" and m_out < 2:
        continue  # a 1+1-lane street is too narrow for a U-turn
      _, xy_out = outbound[(j, m)]
      if maneuver == "uturn":
        gap = np.linalg.norm(xy_out[0] - xy_in[-1])
        conn = geo.connect(xy_in[-1], -u[i], xy_out[0], u[j], PATH_SPACING, stretch=1.1 * 4.5 / gap)
      elif maneuver == "straight":
        conn = _line(xy_in[-1], xy_out[0])
      else:
        conn = geo.connect(xy_in[-1], -u[i], xy_out[0], u[j], PATH_SPACING)
      polylines.append((LANE_SURFACE, geo.resample(conn, 1.0), ids()))  # lanes through the box
      path = geo.extend(geo.concat(xy_in, conn, xy_out), EXTENSION_M, PATH_SPACING)
      s_in = geo.arc_length(xy_in)[-1]
      s_conn = s_in + geo.arc_length(conn)[-1]
      light = next((li for li, l in enumerate(lights) if l.lane_id == lane_id), -1)
      rs.append(Route(path, maneuver, (s_in, s_conn) if maneuver != "straight" else (np.nan, np.nan),
                      stop_s=s_in, light=light, stop_sign=not signal, start_lane=lane_id,
                      start_limit=s_in))  # nobody starts inside the box (no deadlocks)
    routes[lane_id] = rs
  for (i, k), (lane_id, xy_out) in outbound.items():
    routes[lane_id] = [Route(geo.extend(xy_out, EXTENSION_M, PATH_SPACING), start_lane=lane_id)]
  for _, xy, _ in [p for p in polylines if p[0] == LANE_SURFACE]:
    lane_pts.append(xy)
  # Pedestrians: sidewalks along each leg side, corners, crosswalks and jaywalking lines.
  walk_off = [h + 2.0 for h in hw]
  for i in range(len(angles)):
    for sgn in (1, -1):
      side = _line(u[i] * leg_len + sgn * left[i] * walk_off[i],
                   u[i] * (box + 0.5) + sgn * left[i] * walk_off[i])  # inbound walking direction
      ped_paths.append(PedPath(side, "walk"))
      ped_paths.append(PedPath(side[::-1].copy(), "walk"))
      # Jaywalking somewhere along the leg, from this side to the other.
      for r in rng.uniform(box + 10.0, leg_len - 15.0, size=2):
        _jaywalk_line(ped_paths, rng, u[i], sgn * left[i], r, hw[i], walk_off[i])
  for a, b in zip(order, order[1:] + order[:1]):
    diff = np.mod(angles[b] - angles[a], 2 * np.pi)
    if abs(diff - 0.5 * np.pi) > 1e-6:
      continue
    # Walk in along leg a's + side, round the corner, out along leg b's - side.
    in_a = _line(u[a] * leg_len * 0.6 + left[a] * walk_off[a], u[a] * (box + 0.5) + left[a] * walk_off[a])
    out_b = _line(u[b] * (box + 0.5) - left[b] * walk_off[b], u[b] * leg_len * 0.6 - left[b] * walk_off[b])
    corner = geo.connect(in_a[-1], -u[a], out_b[0], u[b], PATH_SPACING, stretch=0.55)
    xy = geo.concat(in_a, corner, out_b)
    turn_s = geo.arc_length(in_a)[-1]
    ped_paths.append(PedPath(xy, "turn", turn_s=turn_s))
    ped_paths.append(PedPath(xy[::-1].copy(), "turn", turn_s=geo.arc_length(xy)[-1] - turn_s - geo.arc_length(corner)[-1]))
  if has_crosswalk:
    for i in range(len(angles)):
      for sgn in (1, -1):
        r_cross = box + 1.75 + 0.6 * sgn  # the two walking directions use either half
        curb = u[i] * r_cross + sgn * left[i] * (hw[i] + 0.9)
        far = u[i] * r_cross - sgn * left[i] * (hw[i] + 0.9)
        approach = _line(u[i] * (r_cross + rng.uniform(6, 25)) + sgn * left[i] * walk_off[i], curb)
        across = _line(curb, far)
        onward = _line(far, u[i] * (r_cross + 25) - sgn * left[i] * walk_off[i])
        xy = geo.concat(approach, across, onward)
        ped_paths.append(PedPath(xy, "cross", curb_s=geo.arc_length(approach)[-1],
                                 crossing=np.stack([curb, far]), turn_s=geo.arc_length(approach)[-1]))
  phases = None
  if signal:
    # Two-phase (opposite legs together, lefts yield to oncoming traffic) or split phasing
    # (each leg in turn); each green is followed by yellow and an all-red clearance.
    two_phase = rng.random() < 0.6
    group = [i % 2 if two_phase else i for i in range(len(angles))]
    num_groups = max(group) + 1
    greens = rng.uniform(12.0, 22.0, size=num_groups) if two_phase else rng.uniform(8.0, 15.0, size=num_groups)
    yellow, clear = 3.0, 2.5
    cycle = float(np.sum(greens + yellow + clear))
    starts = np.concatenate([[0.0], np.cumsum(greens + yellow + clear)[:-1]])
    # Often a green begins around the recorded start (a queue discharges during the scene).
    if rng.random() < 0.75:
      starts = starts - starts[int(rng.integers(num_groups))] + rng.uniform(-6.0, 3.0)
    else:
      starts = starts + rng.uniform(0, cycle)
    phases = np.array([[starts[group[l.leg]], starts[group[l.leg]] + greens[group[l.leg]],
                        starts[group[l.leg]] + greens[group[l.leg]] + yellow, cycle] for l in lights])
  return MapData(kind=kind, road_type=str(rng.choice(["RESIDENTIAL", "OTHER"], p=[0.6, 0.4])),
                 polylines=polylines, lane_centers=np.concatenate(lane_pts), lane_half_width=w / 2,
                 routes=routes, bike_routes=[], ped_paths=ped_paths, parking=[], lights=lights,
                 phases=phases, box_center=np.zeros(2), box_radius=stop_r, speed_limit=limit,
                 extent=leg_len - 1.0)


# ---------------------------------------------------------------------------------------------
# Straight or curved roads: residential streets and highways.
# ---------------------------------------------------------------------------------------------


def _centerline(rng, length: float, min_radius: float) -> np.ndarray:
  """A straight, arc or S-shaped centreline through the origin, PATH_SPACING apart."""
  s = np.arange(-length / 2, length / 2 + 1e-6, PATH_SPACING)
  shape = rng.choice(["straight", "arc", "s"], p=[0.45, 0.35, 0.2])
  if shape == "straight":
    curv = np.zeros_like(s)
  elif shape == "arc":
    curv = np.full_like(s, rng.choice([-1, 1]) / rng.uniform(min_radius, 4 * min_radius))
  else:
    curv = np.sin(2 * np.pi * s / length) / rng.uniform(min_radius, 3 * min_radius)
  h = np.cumsum(curv) * PATH_SPACING
  h -= h[len(h) // 2]
  xy = np.cumsum(np.stack([np.cos(h), np.sin(h)], -1), axis=0) * PATH_SPACING
  return geo.resample(xy - xy[len(xy) // 2], PATH_SPACING)


def _lane_change_path(a: np.ndarray, b: np.ndarray, s0: float, length: float) -> np.ndarray:
  """Blends from polyline a to the parallel polyline b over [s0, s0 + length]; before s0 the
  points are a's own (a driver who changes lanes and one who does not share that stretch)."""
  n = min(len(a), len(b))
  s = geo.arc_length(a[:n])
  t = np.clip((s - s0) / length, 0.0, 1.0)
  wgt = (t * t * (3 - 2 * t))[:, None]
  i0 = max(int(np.searchsorted(s, s0)) - 1, 0)
  return geo.concat(a[:i0 + 1], geo.resample(((1 - wgt) * a[:n] + wgt * b[:n])[i0:], PATH_SPACING))


def _road(rng, kind: str, cfg) -> MapData:
  highway = kind == "highway"
  ids = _Ids(rng)
  length = rng.uniform(520, 680) if highway else rng.uniform(200, 260)
  center = _centerline(rng, length, 700.0 if highway else 120.0)
  w = rng.uniform(3.5, 3.9) if highway else rng.uniform(3.2, 3.7)
  n = int(rng.integers(2, 5)) if highway else 1
  median = rng.uniform(1.5, 6.0) if highway else 0.0
  bike = (not highway) and rng.random() < 0.35
  bike_w = 1.6 if bike else 0.0
  parking_w = 2.4 if (not highway and rng.random() < 0.75) else 0.0
  shoulder = 2.5 if highway else 0.0
  limit = rng.uniform(24.0, 31.0) if highway else rng.uniform(9.0, 13.5)
  lane_type = LANE_FREEWAY if highway else LANE_SURFACE
  polylines, lane_pts, routes = [], [], {}
  lanes = {}  # (direction +1/-1, k) -> (id, xy in driving direction)
  for d in (1, -1):
    for k in range(n):
      off = -d * (median / 2 + (k + 0.5) * w)
      xy = geo.offset(center, off)
      xy = xy if d == 1 else xy[::-1].copy()
      lanes[(d, k)] = (ids(), xy)
      polylines.append((lane_type, xy, lanes[(d, k)][0]))
      lane_pts.append(xy)
  edge = median / 2 + n * w + bike_w + parking_w + shoulder
  for d in (1, -1):
    for k in range(1, n):
      polylines.append((BROKEN_WHITE, geo.resample(geo.offset(center, -d * (median / 2 + k * w)), 1.0), ids()))
    # Road edges and medians run with the road on their left (the WOMD convention): the
    # centreline's direction on the right (d=1) boundary and the left (d=-1) median edge.
    if highway:
      polylines.append((SOLID_YELLOW, geo.resample(geo.offset(center, -d * median / 2), 1.0), ids()))
      mxy = geo.resample(geo.offset(center, -d * (median / 2 - 0.3)), 1.0)
      polylines.append((EDGE_MEDIAN, mxy[::-1].copy() if d == 1 else mxy, ids()))
      polylines.append((SOLID_WHITE, geo.resample(geo.offset(center, -d * (median / 2 + n * w)), 1.0), ids()))
    if bike:
      bxy = geo.offset(center, -d * (median / 2 + n * w + bike_w / 2))
      bxy = bxy if d == 1 else bxy[::-1].copy()
      bid = ids()
      polylines.append((LANE_BIKE, geo.resample(bxy, 1.0), bid))
      polylines.append((SOLID_WHITE, geo.resample(geo.offset(center, -d * (median / 2 + n * w)), 1.0), ids()))
      routes[bid] = [Route(geo.extend(bxy, EXTENSION_M, PATH_SPACING), start_lane=bid)]
    exy = geo.resample(geo.offset(center, -d * edge), 1.0)
    polylines.append((EDGE_BOUNDARY, exy if d == 1 else exy[::-1].copy(), ids()))
  if not highway:
    polylines.append((rng.choice([DOUBLE_YELLOW, BROKEN_YELLOW, PASSING_YELLOW], p=[0.6, 0.2, 0.2]),
                      geo.resample(center, 1.0), ids()))
  s_center = geo.arc_length(center)
  total = s_center[-1]
  # Straight routes and lane changes.
  for (d, k), (lane_id, xy) in lanes.items():
    rs = [Route(geo.extend(xy, EXTENSION_M, PATH_SPACING), start_lane=lane_id)]
    for dk in (-1, 1):
      if (d, k + dk) in lanes:
        s0 = rng.uniform(0.25, 0.6) * total
        lc_len = rng.uniform(40.0, 70.0) if highway else 25.0
        xy_lc = _lane_change_path(xy, lanes[(d, k + dk)][1], s0, lc_len)
        rs.append(Route(geo.extend(xy_lc, EXTENSION_M, PATH_SPACING), "lane_change",
                        (s0, s0 + lc_len), start_lane=lane_id, start_limit=s0))
    routes[lane_id] = rs
  ped_paths, parking, driveways = [], [], []
  if not highway:
    walk = edge + 2.0
    for d in (1, -1):
      side = geo.offset(center, -d * walk)
      ped_paths += [PedPath(side, "walk"), PedPath(side[::-1].copy(), "walk")]
      # Jaywalkers cross anywhere (from side d to side -d).
      for _ in range(2):
        si = int(rng.uniform(0.2, 0.8) * len(center))
        c, nrm = center[si], geo.rot90(geo.directions(center)[si])
        curb, far = c - d * nrm * (edge + 0.9), c + d * nrm * (edge + 0.9)
        tang = geo.directions(center)[si]
        approach = _line(c - d * nrm * walk + tang * rng.uniform(3, 12), curb)
        onward = _line(far, c + d * nrm * walk - tang * 15)
        xy = geo.concat(approach, _line(curb, far), onward)
        ped_paths.append(PedPath(xy, "jaywalk", curb_s=geo.arc_length(approach)[-1],
                                 crossing=np.stack([curb, far])))
    if rng.random() < 0.45:  # a mid-block crosswalk
      si = int(rng.uniform(0.35, 0.65) * len(center))
      c, tang = center[si], geo.directions(center)[si]
      nrm = geo.rot90(tang)
      polylines.append((CROSSWALK, geo.rectangle(c, tang, 2.0, edge), ids()))
      for d in (1, -1):
        curb, far = c - d * nrm * (edge + 0.9) + tang * 0.6 * d, c + d * nrm * (edge + 0.9) + tang * 0.6 * d
        approach = _line(curb - d * nrm * 1.5 + tang * rng.uniform(5, 20), curb)
        onward = _line(far, far + d * nrm * 1.5 - tang * 20)
        xy = geo.concat(approach, _line(curb, far), onward)
        ped_paths.append(PedPath(xy, "cross", curb_s=geo.arc_length(approach)[-1],
                                 crossing=np.stack([curb, far]), turn_s=geo.arc_length(approach)[-1]))
    if rng.random() < 0.3:
      si = int(rng.uniform(0.3, 0.7) * len(center))
      polylines.append((SPEED_BUMP, geo.rectangle(center[si], geo.directions(center)[si], 0.5,
                                                  n * w + bike_w), ids()))
    # Driveways on both sides and the routes into them from the curb lane.
    for d in (1, -1):
      lane_id, xy = lanes[(d, n - 1)]
      s_lane = geo.arc_length(xy)
      for s_d in rng.uniform(0.3, 0.85, size=int(rng.integers(1, 4))) * s_lane[-1]:
        i = int(np.searchsorted(s_lane, s_d))
        tang = geo.directions(xy)[i]
        right = -geo.rot90(tang)
        lat = (w / 2 + bike_w + parking_w)
        mouth = xy[i] + right * (lat + 4.0)
        poly = geo.rectangle(mouth + right * 1.0, right, 5.0, 2.5)
        polylines.append((DRIVEWAY, poly, ids()))
        driveways.append(poly)
        i0 = int(np.searchsorted(s_lane, s_d - 9.0))
        into = geo.connect(xy[i0], tang, mouth + right * 3.0, right, PATH_SPACING, stretch=0.5)
        path = geo.concat(xy[:i0 + 1], into)
        end = geo.arc_length(path)[-1]
        routes[lane_id].append(Route(geo.extend(path, 5.0, PATH_SPACING), "driveway",
                                     (s_lane[i0], end), start_lane=lane_id,
                                     start_limit=s_lane[i0] - 5, end_s=end))
    # Parallel parking along the curbs; some parked cars can pull out into the lane.
    if parking_w > 0:
      for d in (1, -1):
        lane_id, xy = lanes[(d, n - 1)]
        s_lane = geo.arc_length(xy)
        dirs = geo.directions(xy)
        for s_p in np.arange(15.0, s_lane[-1] - 30, 6.5):
          if rng.random() > 0.55:
            continue
          i = int(np.searchsorted(s_lane, s_p))
          right = -geo.rot90(dirs[i])
          spot = xy[i] + right * (w / 2 + bike_w + parking_w / 2)
          i1 = int(np.searchsorted(s_lane, s_p + 14.0))
          out = geo.connect(spot, dirs[i], xy[i1], dirs[i1], PATH_SPACING, stretch=0.4)
          path = geo.extend(geo.concat(out, xy[i1 + 1:]), EXTENSION_M, PATH_SPACING)
          parking.append((spot, float(np.arctan2(dirs[i, 1], dirs[i, 0])),
                          Route(path, "pull_out", (0.0, geo.arc_length(out)[-1]), start_lane=-1)))
  bike_routes = [r for lid, rs in routes.items() for r in rs
                 if any(p[0] == LANE_BIKE and p[2] == lid for p in polylines)]
  road_type = (str(rng.choice(["HIGHWAY", "EXPRESS"], p=[0.7, 0.3])) if highway else
               str(rng.choice(["RESIDENTIAL", "SERVICE", "OTHER"], p=[0.7, 0.15, 0.15])))
  return MapData(kind=kind, road_type=road_type, polylines=polylines,
                 lane_centers=np.concatenate(lane_pts), lane_half_width=w / 2, routes=routes,
                 bike_routes=bike_routes, ped_paths=ped_paths, parking=parking, lights=[],
                 phases=None, box_center=np.zeros(2), box_radius=0.0, speed_limit=limit,
                 driveways=driveways,
                 extent=float(min(np.linalg.norm(center[0]), np.linalg.norm(center[-1]))) - 1.0)


def sample_map(rng: np.random.Generator, kind: str, cfg) -> MapData:
  """A random map of the given kind (see config.map_weights)."""
  if kind in ("four_way_signal", "four_way_stop", "t_junction"):
    return _intersection(rng, kind, cfg)
  if kind in ("residential", "highway"):
    return _road(rng, kind, cfg)
  raise ValueError(f"unknown map kind {kind!r}; expected one of {sorted(cfg.map_weights)}")
