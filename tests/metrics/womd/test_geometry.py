"""Box overlap (separating axes) against polygon clipping, and the angle helpers."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd import geometry as geo


def corners(c, h, l, w):
  d, n = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
  return [c + sx * l / 2 * d + sy * w / 2 * n for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]


def clipped_area(p, q):
  """Sutherland-Hodgman: area of convex polygon p clipped by convex CCW polygon q."""
  out = p
  for i in range(len(q)):
    a, b = q[i], q[(i + 1) % len(q)]
    side = lambda x: (b[0] - a[0]) * (x[1] - a[1]) - (b[1] - a[1]) * (x[0] - a[0])
    inp, out = out, []
    for j in range(len(inp)):
      cur, nxt = inp[j], inp[(j + 1) % len(inp)]
      sc, sn = side(cur), side(nxt)
      if sc >= 0:
        out.append(cur)
      if (sc >= 0) != (sn >= 0):
        out.append(cur + (nxt - cur) * (sc / (sc - sn)))
    if not out:
      return 0.0
  x, y = np.array(out).T
  return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


box = st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-np.pi, np.pi),
                st.floats(0.3, 5), st.floats(0.3, 3))


@settings(max_examples=300, deadline=None)
@given(a=box, b=box)
def test_separating_axes_agree_with_clipped_area(a, b):
  (x1, y1, h1, l1, w1), (x2, y2, h2, l2, w2) = a, b
  area = clipped_area(corners(np.array([x1, y1]), h1, l1, w1),
                      corners(np.array([x2, y2]), h2, l2, w2))
  if 0 < area < 1e-6:
    return  # numerically touching: either answer is within rounding
  got = geo.boxes_overlap(np, np.array([x1, y1]), h1, l1, w1, np.array([x2, y2]), h2, l2, w2)
  assert bool(got) == (area > 0)


def test_touching_degenerate_and_negative_boxes():
  z = np.zeros(2)
  assert not geo.boxes_overlap(np, z, 0.0, 2.0, 2.0, np.array([2.0, 0.0]), 0.0, 2.0, 2.0)
  assert geo.boxes_overlap(np, z, 0.0, 2.0, 2.0, np.array([1.99, 0.0]), 0.0, 2.0, 2.0)
  assert not geo.boxes_overlap(np, z, 0.0, 0.0, 2.0, z, 0.0, 2.0, 2.0)  # zero length
  # -1 x -1 (an invalid state's fill) is a 1 x 1 box.
  assert geo.boxes_overlap(np, z, 0.0, -1.0, -1.0, np.array([0.9, 0.0]), 0.0, 1.0, 1.0)


def test_prediction_headings_first_last_and_circular_mean():
  pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
  h = geo.prediction_headings(np, pts)
  assert h[0] == 0.0 and h[1] == pytest.approx(np.pi / 4) and h[3] == 0.0  # atan2(0, 0)
  # Incoming pi - 0.1 and outgoing -pi + 0.1: the circular mean is pi, not 0.
  pts = np.array([[0.0, 0.0], [-np.cos(0.1), np.sin(0.1)], [-2 * np.cos(0.1), 0.0]])
  assert abs(geo.prediction_headings(np, pts)[1]) == pytest.approx(np.pi)


def test_heading_wrap_in_trajectory_type_uses_minus_pi_to_pi():
  gt = np.zeros((91, 7), np.float32)
  gt[:, 4] = 3.0
  gt[90, 4] = -3.0  # a 0.28 rad change across the wrap: straight
  gt[90, 0] = 10.0 * np.cos(3.0)
  gt[90, 1] = 10.0 * np.sin(3.0)
  gt[:, 5] = 5.0
  got = geo.classify_trajectories(np, gt, np.ones(91, bool), cfg.challenge_config(), np.float64)
  assert int(got) == cfg.STRAIGHT
