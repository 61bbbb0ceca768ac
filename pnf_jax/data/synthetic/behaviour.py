"""Agent dynamics: every agent follows a fixed path; numpy vectorised over agents per step.

Longitudinal control is the intelligent driver model (IDM+ form: the minimum of the free-road
and the interaction terms) against the nearest obstacle on the path ahead (another agent, a red
light's stop line, a stop sign until released, a hold point such as a kerb or a parking spot
until its release time, the end of a driveway). Hidden plans enter here: a planned slow-down
switches the desired speed at `slow_t` with a low jerk (the brake lights come on at `brake_t`,
at or shortly before the command, before the deceleration shows), holds release at `t_go` (a
waiting pedestrian, a parked car pulling out), stop signs are served first come, first served
after each driver's `sign_wait`, and vehicles near an emergency vehicle stop and pull to the
right. (Which route an agent follows, a turn or straight on, is its other hidden plan.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pnf_jax.data.synthetic import maps

DT = 0.1
KIND_VEHICLE, KIND_PEDESTRIAN, KIND_CYCLIST = 0, 1, 2
LOOKAHEAD_POINTS = 12
MAX_CANDIDATES = 8  # obstacles examined per agent and step (nearest first)
ANTICIPATION_S = 1.2  # drivers react to where others will be this soon


@dataclasses.dataclass
class AgentSpecs:
  """Per-agent paths, parameters and hidden plans, N agents, K path points.

  Attributes:
    path: [N,K,2] path points every maps.PATH_SPACING metres.
    path_heading: [N,K] heading (rad) along the path, unwrapped (continuous).
    path_dir: [N,K,2] unit direction along the path (its cosine and sine).
    path_vlim: [N,K] speed limit along the path (lane limit and curvature), m/s.
    s: [N] initial arc length; v: [N] initial speed.
    kind: [N] KIND_*; length, width: [N] box size.
    v_des, headway, gap_min, a_max, b_comf, b_max, jerk: [N] driver parameters.
    stop_s, light, stop_sign: [N] stop line arc length, light index (-1), stop-sign flag.
    end_s: [N] arc length where the agent must rest (inf none).
    hold_s, t_go: [N] hold point and release time in seconds (inf: never released).
    gate: [N,2,2] road crossing a held pedestrian checks for approaching vehicles (nan none).
    gate_yield: [N] the crossing is a marked crosswalk: vehicles yield, so only those too close
      to stop comfortably keep the walker waiting (elsewhere a 1.5 s gap is needed).
    gate_light: [N] light of the traffic the crossing cuts (-1 none): the walker steps off only
      while it is red (the walk phase).
    slow_t, slow_v: [N] planned slow-down start time (inf none) and its target speed.
    brake_t: [N] time the brake lights of a planned slow-down come on (at or before slow_t).
    sign_wait: [N] seconds a vehicle stands at a stop sign before it may go.
    sign_head_start_s: [N] seconds it counts as having arrived earlier at a stop sign than it
      did (a vehicle already waiting there when the scene starts goes first).
    is_ev: [N] emergency vehicle; parked: [N] stationary parked car (no brake lights).
  """
  path: np.ndarray
  path_heading: np.ndarray
  path_dir: np.ndarray
  path_vlim: np.ndarray
  s: np.ndarray
  v: np.ndarray
  kind: np.ndarray
  length: np.ndarray
  width: np.ndarray
  v_des: np.ndarray
  headway: np.ndarray
  gap_min: np.ndarray
  a_max: np.ndarray
  b_comf: np.ndarray
  b_max: np.ndarray
  jerk: np.ndarray
  stop_s: np.ndarray
  light: np.ndarray
  stop_sign: np.ndarray
  end_s: np.ndarray
  hold_s: np.ndarray
  t_go: np.ndarray
  gate: np.ndarray
  gate_yield: np.ndarray
  gate_light: np.ndarray
  slow_t: np.ndarray
  slow_v: np.ndarray
  brake_t: np.ndarray
  sign_wait: np.ndarray
  sign_head_start_s: np.ndarray
  is_ev: np.ndarray
  parked: np.ndarray

  @property
  def num_agents(self) -> int:
    return len(self.s)

  def subset(self, keep: np.ndarray) -> "AgentSpecs":
    return AgentSpecs(**{f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self)})


@dataclasses.dataclass
class Rollout:
  """Simulated states, N agents, T recorded steps.

  Attributes:
    xy: [N,T,2]; heading: [N,T]; speed: [N,T]; velocity: [N,T,2].
    accel_cmd: [N,T] commanded acceleration; brake_light: [N,T] bool.
    s: [N,T] arc length on the path; released_at: [N] time the hold was released (inf never).
    leader: [N,T] index of the agent holding each one back (its lead term lowers the
      acceleration; -1 none).
    yielding: [N,T] bool, stopping for an emergency vehicle.
    light_states: [T,L] traffic-light states.
    blocked_by: [N,N] bool, agent j delayed agent i's road crossing (kerb or pull-out).
  """
  xy: np.ndarray
  heading: np.ndarray
  speed: np.ndarray
  velocity: np.ndarray
  accel_cmd: np.ndarray
  brake_light: np.ndarray
  s: np.ndarray
  leader: np.ndarray
  yielding: np.ndarray
  light_states: np.ndarray
  blocked_by: np.ndarray


# Columns of the path table.
_X, _Y, _H, _C, _S, _VLIM = range(6)  # position, heading, its cosine and sine, speed limit


def _gather(table: np.ndarray, first_row: np.ndarray, last: np.ndarray,
            s: np.ndarray) -> np.ndarray:
  """Linear interpolation of the agents' paths at arc lengths s [N] or [N,J]: [N(,J),C].

  table: [R,C] the agents' path points, each agent's consecutive from `first_row` [N];
  last: [N] each path's last usable index (its point count - 1.001)."""
  col = (-1,) + (1,) * (s.ndim - 1)
  idx = np.clip(s * (1.0 / maps.PATH_SPACING), 0.0, last.reshape(col))
  i0 = idx.astype(np.int64)
  f = (idx - i0)[..., None]
  i0 += first_row.reshape(col)
  a = np.take(table, i0, axis=0)  # np.take: faster than fancy indexing table[i0]
  return a + (np.take(table, i0 + 1, axis=0) - a) * f


def _path_table(specs: list[AgentSpecs]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """All agents' paths as one table of rows (x, y, heading, cos, sin, speed limit): the table
  [R,6], each agent's first row [N], each agent's point count [N]."""
  sizes = [sp.path.shape[:2] for sp in specs]
  points = np.repeat(np.array([k for _, k in sizes], np.int64), [n for n, _ in sizes])
  first_row = np.cumsum(points) - points
  table = np.empty((int(points.sum()), 6))
  r0 = 0
  for sp, (n, k) in zip(specs, sizes):
    rows = table[r0:r0 + n * k].reshape(n, k, 6)
    rows[..., _X:_Y + 1] = sp.path
    rows[..., _H] = sp.path_heading
    rows[..., _C:_S + 1] = sp.path_dir
    rows[..., _VLIM] = sp.path_vlim
    r0 += n * k
  return table, first_row, points


_PATH_FIELDS = ("path", "path_heading", "path_dir", "path_vlim")


def simulate(spec: AgentSpecs, map_data: maps.MapData, num_steps: int, warmup: int,
             substeps: int = 3) -> Rollout:
  """Simulates one scene: `simulate_scenes` of that scene alone."""
  return simulate_scenes([spec], [map_data], num_steps, warmup, substeps)[0]


def simulate_scenes(specs: list[AgentSpecs], map_datas: list[maps.MapData], num_steps: int,
                    warmup: int, substeps: int = 3) -> list[Rollout]:
  """Simulates warmup + num_steps steps of DT (integrated as `1/substeps` fewer, longer steps
  for speed; the arc length re-interpolated at DT along each step's constant acceleration, so
  that speeds stay continuous); returns the last num_steps of each scene.

  Several independent scenes run in one pass: their agents lie side by side in the arrays, so
  numpy's per-call cost (most of the time of a scene of a few dozen agents) is paid once per
  step for all.
  Agents interact only within their scene (pair tests run on a [scene, agent, agent] padding)
  and every value is computed as it would be for the scene alone, bit for bit: elementwise,
  per agent, or per scene in that scene's agent order.
  """
  counts = np.array([sp.num_agents for sp in specs], np.int64)
  offsets = np.concatenate([[0], np.cumsum(counts)])
  n, num_scenes = int(offsets[-1]), len(specs)
  scene_of = np.repeat(np.arange(num_scenes), counts)  # [N] scene of each agent
  local = np.arange(n) - offsets[scene_of]  # [N] index within its scene
  slices = [slice(int(offsets[k]), int(offsets[k + 1])) for k in range(num_scenes)]
  spec = _concatenate_specs(specs)
  table, first_row, path_points = _path_table(specs)
  dt = DT * substeps
  total = (warmup + num_steps + substeps - 1) // substeps + 1
  times = (np.arange(total) * substeps - warmup) * DT
  # Each scene's lights are its own columns of one table; agents index them with an offset.
  scene_lights = [m.light_states(times) for m in map_datas]
  light_offset = np.concatenate([[0], np.cumsum([x.shape[1] for x in scene_lights])])[scene_of]
  lights = np.concatenate(scene_lights, axis=1)
  last_point = path_points - 1.001
  s, v = spec.s.astype(np.float64).copy(), spec.v.astype(np.float64).copy()
  a_prev = np.zeros(n)
  lat = np.zeros(n)
  lat_target = np.zeros(n)
  is_ped = spec.kind == KIND_PEDESTRIAN
  released = np.zeros(n, bool)  # hold points passed
  # Stop signs bind until released; a vehicle that starts past its line is already released.
  sign_done = ~spec.stop_sign.astype(bool) | (spec.s + 0.5 * spec.length > spec.stop_s)
  any_sign = not sign_done.all()
  dwell = np.zeros(n)
  arrival = np.full(n, np.inf)
  yield_wall = np.full(n, np.inf)
  yielding = np.zeros(n, bool)
  path_end = (path_points - 1) * maps.PATH_SPACING - 1.0
  ev_idx = np.flatnonzero(spec.is_ev)
  # How far yielding vehicles pull right: little where parked cars line the curb.
  pull_over = np.array([0.4 if m.parking else 1.3 for m in map_datas])[scene_of]
  box_x = np.array([m.box_center[0] for m in map_datas])[scene_of]
  box_y = np.array([m.box_center[1] for m in map_datas])[scene_of]
  box_reach = np.array([0.75 * m.box_radius for m in map_datas])[scene_of]
  steps_j = np.arange(1, LOOKAHEAD_POINTS + 1, dtype=np.float64)
  rec = {k: np.zeros((total, n)) for k in ("s", "v", "lat", "accel_cmd", "leader", "brake",
                                           "yield")}
  margin = np.where(spec.is_ev, 0.1, 0.4)
  half_len, half_wid = 0.5 * spec.length, 0.5 * spec.width
  gated = np.isfinite(spec.hold_s) & np.isfinite(spec.gate[:, 0, 0])
  walk_gated = gated & (spec.gate_light >= 0)
  gate_light_idx = np.where(spec.gate_light >= 0, spec.gate_light + light_offset, 0)
  has_hold = np.isfinite(spec.hold_s)
  has_light = spec.light >= 0
  light_idx = np.where(has_light, spec.light + light_offset, 0)
  can_light = has_light & ~spec.is_ev
  sqrt_ab = 2.0 * np.sqrt(spec.a_max * spec.b_comf)
  static_wall = np.minimum(spec.end_s, path_end)
  # Pair tests: [scene, agent, agent] with padding; `pad_valid` marks real agents.
  n_pad = max(int(counts.max()) if num_scenes else 1, 1)
  pad_valid = np.zeros((num_scenes, n_pad), bool)
  pad_valid[scene_of, local] = True
  not_self = ~np.eye(n_pad, dtype=bool)
  pad_index = np.arange(n_pad)
  blocked_pad = np.zeros((num_scenes, n_pad, n_pad), bool)  # [k,i,j]: j kept i waiting at its kerb

  def padded(x):  # [N] -> [scenes, n_pad] (0 in the padding)
    out = np.zeros((num_scenes, n_pad), x.dtype)
    out[scene_of, local] = x
    return out

  for step in range(total):
    t = times[step]
    parked_now = spec.parked & ~released
    # Room kept around pedestrians: less around one standing still (at a kerb, off the road).
    ped_margin_all = np.where(is_ped, np.where(v > 0.3, 0.8, 0.3), 0.0)
    drives = ~is_ped & ~parked_now
    # One gather: the current point, the anticipated point and the lookahead points (whose
    # spacing grows with speed).
    spacing = np.clip(0.33 * v + 1.0, 1.2, 5.0)
    d = spacing[:, None] * steps_j[None, :]  # [N,J]
    tab = _gather(table, first_row, last_point,
                  np.concatenate([s[:, None], (s + v * ANTICIPATION_S)[:, None], s[:, None] + d],
                                 axis=1))  # [N,J+2,C]
    cur, pred, ahead_tab = tab[:, 0], tab[:, 1], tab[:, 2:]
    ch, sh = cur[:, _C], cur[:, _S]
    px, py = cur[:, _X] - lat * sh, cur[:, _Y] + lat * ch  # lateral offset to the left
    v_allow = np.sqrt(ahead_tab[..., _VLIM] ** 2 + (1.4 * spec.b_comf)[:, None] * d).min(1)
    v_goal = np.minimum(np.minimum(spec.v_des, v_allow), cur[:, _VLIM])
    v_goal = np.where(t >= spec.slow_t, np.minimum(v_goal, spec.slow_v), v_goal)
    # --- obstacles: other agents on the path ahead of each driver (sparse candidate pairs) ---
    gap = np.full(n, np.inf)  # nearest obstacle, present or anticipated
    gap_now = np.full(n, np.inf)  # nearest obstacle on the path now (bounds the next move)
    anticipated = np.zeros(n, bool)
    lead_v = np.zeros(n)
    leader = np.full(n, -1.0)
    ppx, ppy, pch, psh = padded(px), padded(py), padded(ch), padded(sh)
    dx = ppx[:, None, :] - ppx[:, :, None]  # [scenes, driver, other]
    dy = ppy[:, None, :] - ppy[:, :, None]
    chd, shd = pch[:, :, None], psh[:, :, None]
    along0 = dx * chd + dy * shd
    across0 = dy * chd - dx * shd
    reach = padded(d[:, -1] + 8.0)[:, :, None]
    # Candidates: ahead, within a cone that widens with how much the path ahead bends.
    bend = np.abs(ahead_tab[:, -1, _H] - cur[:, _H])
    cone = padded(np.tan(np.minimum(bend + 0.25, 1.4)))[:, :, None]
    cand = (along0 > -3.0) & (along0 < reach) & (np.abs(across0) < cone * np.maximum(along0, 0.0) + 6.0)
    cand &= (padded(drives) & pad_valid)[:, :, None] & pad_valid[:, None, :] & not_self
    crowded = np.nonzero(cand.sum(2) > MAX_CANDIDATES)
    if len(crowded[0]):  # keep the nearest few per agent
      rx, ry, rc = dx[crowded], dy[crowded], cand[crowded]  # [R, n_pad]
      dist2 = np.where(rc, rx * rx + ry * ry, np.inf)
      nearest = np.argpartition(dist2, MAX_CANDIDATES - 1, axis=1)[:, :MAX_CANDIDATES]
      cand[crowded] = rc & (np.take_along_axis(dist2, nearest, 1).max(1, keepdims=True) >= dist2)
    scene_p, rows, cols = np.nonzero(cand)
    if len(rows):
      ii, jj = offsets[scene_p] + rows, offsets[scene_p] + cols
      # Anticipation: where each agent will be in ANTICIPATION_S (cut-ins, merging turns);
      # axis 0 of the hit test is (now, anticipated).
      pc, ps = pred[:, _C], pred[:, _S]
      agent = np.array([[px, pred[:, _X] - lat * ps], [py, pred[:, _Y] + lat * pc], [ch, pc],
                        [sh, ps]])[:, :, jj, None]  # [4 (x, y, cos, sin), 2, P, 1]
      both_x, both_y, both_c, both_s = agent
      q = ahead_tab[ii]  # [P,J,C]
      cq, sq = q[..., _C], q[..., _S]
      lat_i = lat[ii, None]
      ex = both_x - (q[..., _X] - lat_i * sq)
      ey = both_y - (q[..., _Y] + lat_i * cq)
      along_b = ex * cq + ey * sq
      across_b = ey * cq - ex * sq
      # |cos| and |sin| of the heading difference, from the angle-sum identities.
      cdh = np.abs(both_c * cq + both_s * sq)
      sdh = np.abs(both_s * cq - both_c * sq)
      hl, hw = half_len[jj, None], half_wid[jj, None]
      ext_b = hl * cdh + hw * sdh
      width_i = (half_wid[ii] + margin[ii] + ped_margin_all[jj])[:, None]
      hit_b = ((np.abs(across_b) < width_i + hl * sdh + hw * cdh)
               & (np.abs(along_b) < 0.5 * spacing[ii, None] + ext_b))
      hit, along, ext_l = hit_b[0], along_b[0], ext_b[0]
      now = hit.any(1)
      a0 = along0[scene_p, rows, cols]
      keep = now | (hit_b[1].any(1) & (a0 > 0))
      if keep.any():
        first = np.argmax(hit, axis=1)
        r = np.arange(len(ii))
        g_now = d[ii, first] + along[r, first] - ext_l[r, first] - half_len[ii] - ped_margin_all[jj]
        c0 = ch[jj] * ch[ii] + sh[jj] * sh[ii]  # cos(heading_j - heading_i)
        s0 = sh[jj] * ch[ii] - ch[jj] * sh[ii]
        g_soon = a0 - half_len[jj] * np.abs(c0) - half_wid[jj] * np.abs(s0) - half_len[ii]
        g = np.where(now, g_now, g_soon)[keep]
        c_first = ch[jj] * cq[r, first] + sh[jj] * sq[r, first]
        vj = (v[jj] * np.where(now, c_first, c0))[keep]
        ik, jk = ii[keep], jj[keep]
        order = np.lexsort((g, ik))  # nearest obstacle per agent
        ik_s = ik[order]
        sel = order[np.concatenate([[True], ik_s[1:] != ik_s[:-1]])]
        gap[ik[sel]] = g[sel]
        lead_v[ik[sel]] = np.maximum(vj[sel], 0.0)
        leader[ik[sel]] = jk[sel]
        anticipated[ik[sel]] = ~now[keep][sel]
        np.minimum.at(gap_now, ii[now], g_now[now])
    # --- walls: stop lines, holds, emergency-vehicle yielding, path ends ---
    wall = static_wall
    if can_light.any():
      state = lights[step][light_idx]
      to_line = spec.stop_s - s - half_len
      red = (state == maps.LIGHT_STOP) & (to_line > v * v / (1.6 * spec.b_max))
      yellow = (state == maps.LIGHT_CAUTION) & (to_line > v * v / (2 * spec.b_comf))
      light_wall = can_light & (red | yellow) & (to_line > -0.5)
      wall = np.where(light_wall, np.minimum(wall, spec.stop_s), wall)
    if any_sign:  # (changes nothing in a scene whose signs are all released)
      to_line = spec.stop_s - s - half_len
      at_line = ~sign_done & (to_line < 3.0) & (v < 0.3)
      arrival = np.where(at_line & ~np.isfinite(arrival), t - spec.sign_head_start_s, arrival)
      dwell = np.where(at_line, dwell + dt, dwell)
      # First come, first served (per scene): the earliest arrival goes once it has stood
      # long enough and the scene's box is clear.
      waiting = np.flatnonzero(~sign_done & np.isfinite(arrival))
      if waiting.size:
        in_scene = scene_of[waiting]
        order = np.lexsort((arrival[waiting], in_scene))  # stable: ties go in agent order
        firsts = np.concatenate([[True], in_scene[order][1:] != in_scene[order][:-1]])
        first = waiting[order[firsts]]  # each scene's earliest arrival
        first = first[dwell[first] >= spec.sign_wait[first]]
        if first.size:
          inbox = drives & (np.hypot(px - box_x, py - box_y) < box_reach)
          box_busy = np.bincount(scene_of[inbox], minlength=num_scenes) > 0
          sign_done[first[~box_busy[scene_of[first]]]] = True
      sign_done |= spec.is_ev & (to_line < 0.5)
      any_sign = not sign_done.all()
      wall = np.where(~sign_done, np.minimum(wall, spec.stop_s), wall)
    hold = has_hold & ~released
    if hold.any():
      due = hold & (t >= spec.t_go)
      if walk_gated.any():  # walkers at a signalled crosswalk wait for the walk phase
        due &= ~walk_gated | (lights[step][gate_light_idx] == maps.LIGHT_STOP)
      due_gated = due & gated
      if due_gated.any() and step % 2 == 0:  # kerb checks every other step
        rows = np.flatnonzero(due_gated)  # [R] agents at their kerb, each against its scene
        scene_r = scene_of[rows]
        cols = offsets[scene_r][:, None] + pad_index[None, :]  # [R, n_pad]
        col_ok = pad_index[None, :] < counts[scene_r][:, None]
        cols = np.where(col_ok, cols, rows[:, None])
        danger = _crossing_blocked(spec, rows, cols, np.stack([px, py], -1), ch, sh, v,
                                   drives) & col_ok  # [R, n_pad]
        blocked_pad[scene_r, local[rows]] |= danger
        due[rows] &= ~danger.any(1)
      elif due_gated.any():
        due &= ~gated  # decided at the next check
      released |= due
      hold &= ~due
      wall = np.where(hold, np.minimum(wall, spec.hold_s + half_len), wall)
    for e in ev_idx:  # in agent order within each scene
      sl = slices[scene_of[e]]
      ex_, ey_ = px[sl] - px[e], py[sl] - py[e]
      ahead = ex_ * ch[e] + ey_ * sh[e]
      trigger = (drives[sl] & ~spec.is_ev[sl] & (np.hypot(ex_, ey_) < 70.0) & (ahead > -4.0)
                 & ~yielding[sl])
      stop_at = s[sl] + np.maximum(v[sl] * v[sl] / (2 * spec.b_comf[sl]), 3.0) + half_len[sl]
      same_dir = ch[sl] * ch[e] + sh[sl] * sh[e] > 0.3
      pull = pull_over[sl]
      yield_wall[sl] = np.where(trigger, stop_at, yield_wall[sl])
      lat_target[sl] = np.where(trigger, np.where(same_dir, -pull, -0.6 * pull), lat_target[sl])
      yielding[sl] |= trigger
      passed = yielding[sl] & (ahead < -12.0)
      yielding[sl] &= ~passed
      yield_wall[sl] = np.where(passed, np.inf, yield_wall[sl])
      lat_target[sl] = np.where(passed, 0.0, lat_target[sl])
      lat_target[e] = 1.0
    if ev_idx.size:
      wall = np.minimum(wall, np.where(yielding, yield_wall, np.inf))
    wall_gap = wall - s - half_len
    # --- IDM+ ---
    ratio = v / np.maximum(v_goal, 0.05)
    a_free = np.maximum(spec.a_max * (1.0 - ratio ** 4), -spec.b_comf)
    s_lead = spec.gap_min + np.maximum(0.0, v * spec.headway + v * (v - lead_v) / sqrt_ab)
    a_lead = spec.a_max * (1.0 - (s_lead / np.maximum(gap, 0.05)) ** 2)
    # Someone about to cut in is met with firm but comfortable braking, not an emergency stop.
    a_lead = np.where(anticipated, np.maximum(a_lead, -1.5 * spec.b_comf), a_lead)
    s_wall = spec.gap_min + np.maximum(0.0, v * spec.headway + v * v / sqrt_ab)
    a_wall = spec.a_max * (1.0 - (s_wall / np.maximum(wall_gap + 0.3 * spec.gap_min, 0.05)) ** 2)
    a_cmd = np.minimum(np.minimum(a_free, a_lead), a_wall)
    a_cmd = np.clip(a_cmd, -spec.b_max, spec.a_max)
    # Comfortable changes are jerk limited (brake lights lead the deceleration); urgent ones not.
    lo = np.where(a_cmd < -spec.b_comf - 0.5, -np.inf, -spec.jerk * dt)
    a = a_prev + np.clip(a_cmd - a_prev, lo, 3.0 * dt)
    v_new = np.maximum(v + a * dt, 0.0)
    room = np.maximum(np.minimum(gap_now, wall_gap) - 0.05, 0.0)
    ds = np.minimum(0.5 * (v + v_new) * dt, room)
    a_prev = np.where(v_new <= 0.0, 0.0, a)
    rec["s"][step] = s
    rec["v"][step] = v
    rec["lat"][step] = lat
    rec["accel_cmd"][step] = a_cmd
    # The leader counts only while it holds the agent back (for who-reacted-to-whom).
    rec["leader"][step] = np.where(a_lead < a_free - 0.05, leader, -1.0)
    rec["brake"][step] = ~parked_now & ~is_ped & ((a_cmd < -0.35) | (v < 0.2))
    rec["yield"][step] = yielding
    s = s + ds
    v = np.where(ds < room, v_new, np.minimum(v_new, ds / dt))
    lat = lat + np.clip(lat_target - lat, -0.08 * substeps, 0.08 * substeps)
  # Back to DT: interpolate arc length and lateral offset, hold the discrete signals.
  fine_t = np.arange(warmup, warmup + num_steps) * DT
  coarse_t = np.arange(total) * dt
  w_idx = np.clip(np.floor(fine_t / dt + 1e-9).astype(np.int64), 0, total - 2)
  frac = (fine_t - coarse_t[w_idx]) / dt
  lerp = lambda x: (x[w_idx] + (x[w_idx + 1] - x[w_idx]) * frac[:, None]).T  # [N,T]
  lat_f = lerp(rec["lat"])
  # s(tau) = s_k + v_k tau + c tau^2 through both ends (the trapezoid step's own motion); a
  # step cut short by an obstacle (that would need to reverse) is linear.
  s0, v0 = rec["s"][w_idx], rec["v"][w_idx]
  ds = rec["s"][w_idx + 1] - s0
  tau = (frac * dt)[:, None]
  quad = s0 + v0 * tau + (ds - v0 * dt) * (tau / dt) ** 2
  s_f = np.where(ds >= 0.5 * v0 * dt, quad, s0 + ds * frac[:, None]).T
  held = lambda x: x[w_idx].T
  tab = _gather(table, first_row, last_point, s_f)
  xy = np.stack([tab[..., _X] - lat_f * tab[..., _S], tab[..., _Y] + lat_f * tab[..., _C]], -1)
  heading = tab[..., _H]
  speed = np.gradient(s_f, DT, axis=1)
  speed = np.maximum(speed, 0.0)
  velocity = np.gradient(xy, DT, axis=1)
  velocity = np.where((speed < 0.05)[..., None], 0.0, velocity)
  heading = np.arctan2(np.sin(heading), np.cos(heading))
  # A planned slow-down lights the brakes from brake_t (the foot on the pedal) on, at DT.
  t_f = (np.arange(num_steps) * DT)[None, :]
  pre_brake = (t_f >= spec.brake_t[:, None]) & (t_f < spec.slow_t[:, None] + dt)
  brake = held(rec["brake"]).astype(bool) | (pre_brake & ~spec.parked[:, None] & ~is_ped[:, None])
  leader_f = held(rec["leader"]).astype(np.int64)
  leader_f = np.where(leader_f >= 0, leader_f - offsets[scene_of][:, None], -1)  # scene's index
  accel_f, yield_f = held(rec["accel_cmd"]), held(rec["yield"]).astype(bool)
  return [Rollout(xy=xy[sl], heading=heading[sl], speed=speed[sl], velocity=velocity[sl],
                  accel_cmd=accel_f[sl], brake_light=brake[sl], s=s_f[sl], leader=leader_f[sl],
                  yielding=yield_f[sl], light_states=m.light_states(np.arange(num_steps) * DT),
                  blocked_by=blocked_pad[k, :sl.stop - sl.start, :sl.stop - sl.start])
          for k, (sl, m) in enumerate(zip(slices, map_datas))]


def _concatenate_specs(specs: list[AgentSpecs]) -> AgentSpecs:
  """The scenes' agents in one AgentSpecs, without their paths (see _path_table)."""
  return AgentSpecs(**{f.name: None if f.name in _PATH_FIELDS else
                       np.concatenate([getattr(sp, f.name) for sp in specs])
                       for f in dataclasses.fields(AgentSpecs)})


def _crossing_blocked(spec: AgentSpecs, rows, cols, pos, ch, sh, v, drives) -> np.ndarray:
  """[R,C]: whether moving vehicle cols[r, c], not yet past it, is too close to the road
  crossing of agent rows[r] (which has one: a finite gate); pos [N,2], ch, sh, v, drives [N]:
  every agent's state."""
  a, b = spec.gate[rows, 0], spec.gate[rows, 1]  # [R,2]
  ab = b - a
  denom = np.maximum(np.sum(ab * ab, -1), 1e-6)
  p = pos[cols]  # [R,C,2]
  ap = p - a[:, None, :]
  t = np.clip(np.einsum("ijk,ik->ij", ap, ab) / denom[:, None], 0.0, 1.0)
  closest = a[:, None, :] + t[..., None] * ab[:, None, :]
  to = closest - p
  dist = np.linalg.norm(to, axis=-1)
  half = 0.5 * spec.length[cols]
  heading_to = to[..., 0] * ch[cols] + to[..., 1] * sh[cols] > -half
  # A 1.5 s gap (at least 5 m); at a crosswalk, the distance the vehicle needs to stop.
  stopping = np.maximum(4.0, v * v / (2.0 * spec.b_comf) + 0.5 * v)
  reach = np.where(spec.gate_yield[rows][:, None], stopping[cols], np.maximum(5.0, 1.5 * v)[cols])
  return drives[cols] & (v[cols] > 0.5) & heading_to & (dist < reach + half)
