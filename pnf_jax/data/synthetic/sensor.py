"""What the self-driving car sees and what is kept: plausibility filtering, the SDC, track
validity (range, occlusion by vehicles, dropouts), targets and objects of interest."""

from __future__ import annotations

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import behaviour

# Physical limits per class: (min accel, max accel, max speed, max yaw rate), SI units.
LIMITS = {"vehicle": (-9.0, 5.0, 45.0, 1.6), "cyclist": (-6.0, 3.5, 14.0, 2.5),
          "pedestrian": (-4.0, 4.0, 6.5, 7.0)}


def box_corners(xy: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
  """[...,4,2] corners of oriented boxes."""
  c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
  lx = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(length)[..., None]
  wy = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(width)[..., None]
  return np.stack([xy[..., None, 0] + c * lx - s * wy, xy[..., None, 1] + s * lx + c * wy], -1)


def overlapping_pairs(xy, heading, length, width) -> np.ndarray:
  """[P,2] agent index pairs whose boxes overlap at some step (separating-axis test).

  xy [N,T,2], heading [N,T], length/width [N].
  """
  n, g = xy.shape[:2]
  radius = 0.5 * np.hypot(length, width)
  # Coarse pass every 4th step; the margin covers how far two agents can close in 3 steps.
  step_len = np.linalg.norm(np.diff(xy, axis=1), axis=-1).max(1, initial=0.0)
  coarse = xy[:, ::4]
  dist = np.linalg.norm(coarse[:, None] - coarse[None, :], axis=-1).min(-1)  # [N,N]
  reach = radius[:, None] + radius[None, :] + 3.0 * (step_len[:, None] + step_len[None, :])
  pi, pj = np.nonzero(np.triu(dist < reach, 1))
  if len(pi) == 0:
    return np.zeros((0, 2), np.int64)
  close = np.linalg.norm(xy[pi] - xy[pj], axis=-1) < (radius[pi] + radius[pj])[:, None]  # [P,T]
  p, t = np.nonzero(close)
  if len(p) == 0:
    return np.zeros((0, 2), np.int64)
  i, j = pi[p], pj[p]
  ci = box_corners(xy[i, t], heading[i, t], length[i], width[i])
  cj = box_corners(xy[j, t], heading[j, t], length[j], width[j])
  separated = np.zeros(len(i), bool)
  for h in (heading[i, t], heading[j, t]):
    for axis in (np.stack([np.cos(h), np.sin(h)], -1), np.stack([-np.sin(h), np.cos(h)], -1)):
      proj_i = np.einsum("pkc,pc->pk", ci, axis)
      proj_j = np.einsum("pkc,pc->pk", cj, axis)
      separated |= (proj_i.max(1) < proj_j.min(1)) | (proj_j.max(1) < proj_i.min(1))
  pairs = np.stack([i[~separated], j[~separated]], -1)
  return np.unique(pairs, axis=0) if len(pairs) else pairs


def implausible_agents(ro, spec, meta) -> np.ndarray:
  """[N] agents to remove: one of each overlapping pair, and any beyond physical limits."""
  n = spec.num_agents
  bad = np.zeros(n, bool)
  accel = np.diff(ro.speed, axis=1) / behaviour.DT
  yaw = np.diff(np.unwrap(ro.heading, axis=1), axis=1) / behaviour.DT
  moving = ro.speed[:, 1:] > 0.3
  for cls, (a_lo, a_hi, v_hi, w_hi) in LIMITS.items():
    m = meta.agent_class == cls
    bad |= m & ((accel.min(1) < a_lo) | (accel.max(1) > a_hi) | (ro.speed.max(1) > v_hi)
                | (np.abs(np.where(moving, yaw, 0.0)).max(1) > w_hi))
  pairs = overlapping_pairs(ro.xy, ro.heading, spec.length, spec.width)
  for i, j in pairs:
    if bad[i] or bad[j]:
      continue
    bad[i if meta.priority[i] < meta.priority[j] else j] = True
  return bad


def choose_sdc(rng, ro, spec, meta, m) -> int:
  """A moving or queued vehicle near the map centre that stays on the map (-1 if none)."""
  c = womd_spec.CURRENT_INDEX
  near = np.linalg.norm(ro.xy[:, c] - m.box_center, axis=1) < 45.0
  on_map = (np.linalg.norm(ro.xy - m.box_center, axis=-1) < m.extent).all(1)
  cand = np.flatnonzero((meta.agent_class == "vehicle") & ~spec.parked & ~spec.is_ev & near
                        & on_map & (meta.vehicle_type != "BUS"))
  if len(cand) == 0:
    return -1
  return int(rng.choice(cand))


def _ray_blocked(origin, target, corners) -> np.ndarray:
  """Whether segments origin->target cross convex boxes.

  origin [T,2], target [T,A,R,2], corners [T,B,4,2] -> [T,A,R,B].
  """
  # Liang-Barsky against each box in its own frame.
  c0, c1, c3 = corners[:, :, 0], corners[:, :, 1], corners[:, :, 3]
  center = 0.5 * (corners[:, :, 0] + corners[:, :, 2])  # [T,B,2]
  ax_l = c0 - c1
  ax_w = c0 - c3
  half_l = 0.5 * np.linalg.norm(ax_l, axis=-1)
  half_w = 0.5 * np.linalg.norm(ax_w, axis=-1)
  ax_l = ax_l / np.maximum(2 * half_l[..., None], 1e-6)
  ax_w = ax_w / np.maximum(2 * half_w[..., None], 1e-6)
  p0 = origin[:, None, :] - center  # [T,B,2]
  dvec = target - origin[:, None, None, :]  # [T,A,R,2]
  dx, dy = dvec[..., 0, None], dvec[..., 1, None]  # [T,A,R,1]
  t_lo = t_hi = None
  for ax, half in ((ax_l, half_l), (ax_w, half_w)):
    h = half[:, None, None, :]  # [T,1,1,B]
    pos = np.sum(p0 * ax, -1)[:, None, None, :]
    vel = dx * ax[:, None, None, :, 0] + dy * ax[:, None, None, :, 1]  # [T,A,R,B]
    # A ray along the slab (vel 0) gets infinite bounds of the right signs from IEEE
    # arithmetic: (-inf, inf) inside the slab, an empty interval outside.
    with np.errstate(divide="ignore", invalid="ignore"):
      inv = 1.0 / vel
      ta = (-h - pos) * inv
      tb = (h - pos) * inv
    lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
    t_lo = np.maximum(lo, 0.0) if t_lo is None else np.maximum(t_lo, lo)
    t_hi = np.minimum(hi, 1.0) if t_hi is None else np.minimum(t_hi, hi)
  return t_lo < t_hi


def observe(rng, ro, spec, meta, sdc: int, cfg, m_extent: float = np.inf):
  """Returns (visible [N,91] bool, occluded_fraction [N] at the current step)."""
  n, g = ro.xy.shape[:2]
  rel = ro.xy - ro.xy[sdc][None]
  dist = np.linalg.norm(rel, axis=-1)
  visible = dist < cfg.sensor_range_m
  visible &= np.linalg.norm(ro.xy, axis=-1) < m_extent  # off the drawn map: not in the record
  blockers = np.flatnonzero((meta.agent_class == "vehicle") & (spec.width > 1.5))
  blockers = blockers[blockers != sdc]
  occluded_fraction = np.zeros(n)
  if len(blockers):
    # Every third step (occlusion changes slowly), held for the steps after.
    stride = 3
    steps = np.arange(0, g, stride)
    corners = box_corners(ro.xy[blockers][:, steps].transpose(1, 0, 2), ro.heading[blockers][:, steps].T,
                          spec.length[blockers][None], spec.width[blockers][None])  # [T,B,4,2]
    # Three sight points per agent: centre and the two sides as seen from the SDC.
    perp = np.stack([-rel[..., 1], rel[..., 0]], -1) / np.maximum(dist[..., None], 1e-6)
    half = 0.45 * spec.width[:, None, None]
    pts = np.stack([ro.xy, ro.xy + perp * half, ro.xy - perp * half], 2)[:, steps]  # [N,T,3,2]
    # In float32 (centimetre accuracy is plenty for a line of sight; half the memory traffic).
    f32 = lambda x: x.astype(np.float32)
    blocked = _ray_blocked(f32(ro.xy[sdc, steps]), f32(pts.transpose(1, 0, 2, 3)),
                           f32(corners))  # [T,N,3,B]
    self_block = blockers[None, None, None, :] == np.arange(n)[None, :, None, None]
    blocked = (blocked & ~self_block).any(-1).transpose(1, 0, 2)  # [N,T/stride,3]
    blocked = np.repeat(blocked, stride, axis=1)[:, :g]
    hidden = blocked.all(-1) & (dist > cfg.occlusion_min_distance_m)
    visible &= ~hidden
    occluded_fraction = blocked[:, womd_spec.CURRENT_INDEX].mean(-1)
  # Random tracking dropouts.
  for a in np.flatnonzero(rng.random(n) < cfg.dropout_probability):
    start = int(rng.integers(0, g - 2))
    visible[a, start:start + int(rng.integers(2, 9))] = False
  visible[sdc] = True
  return visible, occluded_fraction


def choose_targets(rng, seen, visible, labels, meta, sdc, max_targets, speed) -> list[int]:
  """Up to `max_targets` agents with valid current and mostly valid future, best first.

  Like WOMD's selection of interesting agents, the ones whose near future a hidden plan decides
  (meta.decision: turn-or-straight vehicles at a manoeuvre, planned slow-downs, walkers at a
  kerb, parked cars that may pull out) come first, whichever way their plan goes; then agents
  doing something (signals, turns, crossings), pedestrians and cyclists; fully still agents
  only when there is little else. At least one pedestrian and one cyclist when there is one,
  placed third and fourth (after the two best).
  """
  c = womd_spec.CURRENT_INDEX
  future_ok = visible[:, womd_spec.NUM_HISTORY:].mean(1) >= 0.75
  cand = [int(a) for a in seen if a != sdc and visible[a, c] and future_ok[a] and visible[a, :c].sum() >= 3]
  if not cand:
    return []
  score = {}
  for a in cand:
    lab = labels[a]
    s = rng.random()
    s += 2.0 * bool(meta.decision[a])
    s += 0.5 * sum(lab.get(q) == "YES" for q in ("turn", "u_turn", "cross", "emergency_vehicle"))
    s += 0.3 * sum(lab.get(q) == "YES" for q in ("slow_down", "jaywalking", "waiting"))
    s += 0.5 * (lab.get("signal") not in (None, "NONE"))
    s -= 1.5 * (lab.get("parked") == "YES")
    s -= 1.0 * (speed[a, c:].max() < 0.5)  # still for the whole future
    s += 0.8 * (meta.agent_class[a] != "vehicle")
    score[a] = s
  movers = [a for a in cand if score[a] > -0.5]
  if len(movers) >= 2:
    cand = movers
  ranked = sorted(cand, key=score.get, reverse=True)
  chosen = ranked[:max_targets]
  promoted = []
  for cls in ("pedestrian", "cyclist"):  # at least one of each when there is one
    of_cls = [a for a in ranked if meta.agent_class[a] == cls]
    if not of_cls:
      continue
    vehicles = [a for a in chosen if meta.agent_class[a] == "vehicle"]
    if of_cls[0] not in chosen:
      if len(vehicles) <= 1:
        continue
      chosen.remove(vehicles[-1])  # replaces the last vehicle
      chosen.append(of_cls[0])
    promoted.append(of_cls[0])
  # Best first, except that the best pedestrian and cyclist come right after the two best
  # agents: readers that keep only the first few targets (the demo keeps 4) still get every
  # class when the scene has it, as WOMD's type-balanced selection does. Otherwise the rare
  # cyclists fall off the end and the per-type average rests on a handful of them.
  order = [a for a in sorted(chosen, key=score.get, reverse=True) if a not in promoted]
  return order[:2] + promoted + order[2:]


def objects_of_interest(ro, visible, seen, sdc) -> list[int]:
  """The most interacting pair (one brakes for the other most often), or none."""
  c = womd_spec.CURRENT_INDEX
  ok = np.zeros(ro.xy.shape[0], bool)
  ok[seen] = visible[seen, c]
  counts = {}
  braking = ro.accel_cmd[:, c:] < -1.0
  for i in np.flatnonzero(ok):
    leaders = ro.leader[i, c:][braking[i]]
    for j in np.unique(leaders[leaders >= 0]):
      if ok[j]:
        counts[(int(i), int(j))] = int((leaders == j).sum())
  if not counts:
    return []
  i, j = max(counts, key=counts.get)
  return [i, j] if counts[(i, j)] >= 5 else []
