"""Array-generic geometry of the WOMD metrics: box overlap, speed scale, trajectory types.

Every function takes the array module `xp` (numpy or jax.numpy) so the same statements run
on the host in float64 (bit-faithful to the official op, which computes in double) and inside
`jax.jit` (float32 unless jax_enable_x64 is on).
"""

from __future__ import annotations

import numpy as np

from pnf_jax.metrics.womd import config as cfg


def boxes_overlap(xp, c1, h1, l1, w1, c2, h2, l2, w2):
  """Whether two rotated rectangles intersect with positive area (shapes broadcast).

  The op counts an overlap when the clipped intersection polygon has area > 0, so touching
  edges are not an overlap. For two convex polygons that is exactly "no separating axis with
  even a touching gap", and for rectangles the candidate axes are the 4 edge normals
  (separating-axis theorem): far cheaper than clipping and branch free.

  Args:
    xp: numpy or jax.numpy.
    c1, c2: [..., 2] centres. h1, h2: [...] headings (rad). l1, w1, l2, w2: [...] sizes.

  Returns:
    [...] bool.
  """
  # A box with both sizes negative (the -1 fill of an invalid state) is the same rectangle
  # turned by pi, which is what the op's corner construction gives; a zero size has no area.
  l1, w1, l2, w2 = xp.abs(l1), xp.abs(w1), xp.abs(l2), xp.abs(w2)
  d1x, d1y = xp.cos(h1), xp.sin(h1)
  d2x, d2y = xp.cos(h2), xp.sin(h2)
  dx, dy = c2[..., 0] - c1[..., 0], c2[..., 1] - c1[..., 1]
  overlap = (l1 > 0) & (w1 > 0) & (l2 > 0) & (w2 > 0)
  for ux, uy in ((d1x, d1y), (-d1y, d1x), (d2x, d2y), (-d2y, d2x)):
    e1 = 0.5 * l1 * xp.abs(d1x * ux + d1y * uy) + 0.5 * w1 * xp.abs(d1x * uy - d1y * ux)
    e2 = 0.5 * l2 * xp.abs(d2x * ux + d2y * uy) + 0.5 * w2 * xp.abs(d2x * uy - d2y * ux)
    overlap = overlap & (xp.abs(dx * ux + dy * uy) < e1 + e2)
  return overlap


def bounding_radius(xp, length, width):
  """Radius of the circle around a box centre that contains the box (a cheap pre-filter)."""
  return 0.5 * xp.hypot(length, width)


def prediction_headings(xp, points):
  """Headings of the op's predicted boxes from the predicted points [..., S, 2] -> [..., S].

  First step: direction 0 -> 1; last: S-2 -> S-1; others: the circular mean of the incoming
  and outgoing directions. atan2(0, 0) = 0 for a zero displacement.
  """
  seg = points[..., 1:, :] - points[..., :-1, :]
  angle = xp.arctan2(seg[..., 1], seg[..., 0])  # [..., S-1]
  inner = xp.arctan2(xp.sin(angle[..., 1:]) + xp.sin(angle[..., :-1]),
                     xp.cos(angle[..., 1:]) + xp.cos(angle[..., :-1]))
  return xp.concatenate([angle[..., :1], inner, angle[..., -1:]], axis=-1)


def speed_scale(xp, velocity, config: cfg.MotionMetricsConfig, dtype):
  """The miss-threshold scale from the speed [..., 2] (the op reads the current step)."""
  lo, hi = config.f32("speed_lower_bound"), config.f32("speed_upper_bound")
  s_lo, s_hi = config.f32("speed_scale_lower"), config.f32("speed_scale_upper")
  v = xp.hypot(velocity[..., 0].astype(dtype), velocity[..., 1].astype(dtype))
  fraction = (v - lo) / (hi - lo)
  scale = s_lo + (s_hi - s_lo) * fraction
  return xp.where(v < lo, s_lo, xp.where(v > hi, s_hi, scale))


def _normalize_angle_f32(xp, rad):
  """The op's NormalizeAngle<float>: wrap to [-pi, pi) with its float32 PositiveModulo."""
  f32 = xp.float32
  lo, y = f32(-np.pi), f32(2 * np.float32(np.pi))
  x = (rad - lo).astype(f32)
  modulo = x - xp.trunc(x * (f32(1) / y)) * y
  shifted = y + modulo
  wrapped = xp.where(modulo >= 0, modulo, xp.where(shifted >= y, f32(0), shifted))
  return (wrapped + lo).astype(f32)


def classify_trajectories(xp, gt, gt_valid, config: cfg.MotionMetricsConfig, dtype):
  """Trajectory type of each track from its whole future GT (shared/notes/METRICS.md A5).

  Args:
    xp: numpy or jax.numpy.
    gt: [..., 91, 7] float32 (x, y, length, width, heading, vx, vy).
    gt_valid: [..., 91] bool.
    config: the metrics config.
    dtype: the "double" dtype (float64 on the exact path).

  Returns:
    [...] int32 trajectory type, -1 where the track is unclassifiable (invalid current
    state or no valid future state).
  """
  cur = config.current_track_step
  f32 = xp.float32
  future_valid = gt_valid[..., cur + 1:]
  num_future = future_valid.shape[-1]
  # Index of the last valid future state (0 if none; masked below).
  rev_first = xp.argmax(future_valid[..., ::-1], axis=-1)
  last = cur + num_future - rev_first
  has_end = xp.any(future_valid, axis=-1)
  start = gt[..., cur, :]
  end = xp.take_along_axis(gt, last[..., None, None], axis=-2)[..., 0, :]
  xd = end[..., 0].astype(dtype) - start[..., 0].astype(dtype)
  yd = end[..., 1].astype(dtype) - start[..., 1].astype(dtype)
  displacement = xp.hypot(xd, yd)
  heading_diff = _normalize_angle_f32(xp, (end[..., 4] - start[..., 4]).astype(f32))
  ang = -start[..., 4].astype(dtype)
  c, s = xp.cos(ang), xp.sin(ang)
  rot_x, rot_y = xd * c - yd * s, xd * s + yd * c
  # std::hypot on float arguments returns float.
  start_speed = xp.hypot(start[..., 5].astype(dtype), start[..., 6].astype(dtype)).astype(f32)
  end_speed = xp.hypot(end[..., 5].astype(dtype), end[..., 6].astype(dtype)).astype(f32)
  max_speed = xp.maximum(start_speed, end_speed)
  dx, dy = rot_x.astype(f32), rot_y.astype(f32)
  straight_limit = f32(np.pi / 6.0)
  turn = xp.where(dy < 0, xp.where(dx < 0, cfg.RIGHT_U_TURN, cfg.RIGHT_TURN),
                  xp.where(dx < 0, cfg.LEFT_U_TURN, cfg.LEFT_TURN))
  straight = xp.where(xp.abs(rot_y) < 2.5, cfg.STRAIGHT,
                      xp.where(dy < 0, cfg.STRAIGHT_RIGHT, cfg.STRAIGHT_LEFT))
  kind = xp.where(xp.abs(heading_diff) < straight_limit, straight, turn)
  kind = xp.where((max_speed < f32(2.0)) & (displacement < 3.0), cfg.STATIONARY, kind)
  classifiable = gt_valid[..., cur] & has_end
  return xp.where(classifiable, kind, -1).astype(xp.int32)
