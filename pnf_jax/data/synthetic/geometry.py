"""Planar polyline helpers of the generator (numpy, [K,2] arrays in metres)."""

from __future__ import annotations

import math

import numpy as np


def rot90(v: np.ndarray) -> np.ndarray:
  """Rotates [...,2] vectors by +90 degrees (the left normal of a heading)."""
  return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def unit(angle: float) -> np.ndarray:
  return np.array([np.cos(angle), np.sin(angle)])


def arc_length(xy: np.ndarray) -> np.ndarray:
  """[K] cumulative length along a [K,2] polyline, starting at 0."""
  d = np.diff(xy, axis=0)
  out = np.zeros(len(xy))
  np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=out[1:])
  return out


def resample(xy: np.ndarray, spacing: float) -> np.ndarray:
  """Points every `spacing` metres along the polyline (both ends kept)."""
  if len(xy) == 2:  # a segment: no interpolation needed
    d = xy[1] - xy[0]
    n = max(math.ceil(math.hypot(d[0], d[1]) / spacing), 1)
    return xy[0] + d * (np.arange(n + 1) * (1.0 / n))[:, None]
  s = arc_length(xy)
  if s[-1] < 1e-6:
    return xy[:1].copy()
  n = max(math.ceil(s[-1] / spacing), 1)
  t = np.arange(n + 1) * (s[-1] / n)
  t[-1] = s[-1]
  # Drop duplicated vertices so that np.interp sees increasing abscissae.
  keep = np.empty(len(s), bool)
  keep[0] = True
  np.greater(s[1:] - s[:-1], 1e-9, out=keep[1:])
  out = np.empty((n + 1, 2))
  out[:, 0] = np.interp(t, s[keep], xy[keep, 0])
  out[:, 1] = np.interp(t, s[keep], xy[keep, 1])
  return out


def directions(xy: np.ndarray) -> np.ndarray:
  """[K,2] unit direction to the next point; the last point repeats the previous one."""
  if len(xy) < 2:
    return np.zeros_like(xy)
  d = np.diff(xy, axis=0)
  d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
  return np.concatenate([d, d[-1:]], axis=0)


def headings(xy: np.ndarray) -> np.ndarray:
  d = directions(xy)
  return np.arctan2(d[:, 1], d[:, 0])


def curvature(xy: np.ndarray) -> np.ndarray:
  """[K] absolute curvature (1/m) of an evenly spaced polyline."""
  h = np.unwrap(headings(xy))
  s = arc_length(xy)
  k = np.abs(np.gradient(h, s)) if len(xy) > 2 else np.zeros(len(xy))
  return k


def offset(xy: np.ndarray, distance: float) -> np.ndarray:
  """The polyline shifted by `distance` along its left normal."""
  return xy + distance * rot90(directions(xy))


def bezier(p0, c0, c1, p1, spacing: float = 0.5) -> np.ndarray:
  """A cubic Bezier curve from p0 to p1 with control points c0, c1, evenly resampled."""
  t = np.linspace(0.0, 1.0, 60)[:, None]
  pts = ((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1
         + t ** 3 * p1)
  return resample(pts, spacing)


def connect(p0, h0, p1, h1, spacing: float = 0.5, stretch: float | None = None) -> np.ndarray:
  """A smooth curve leaving p0 along unit heading h0 and arriving at p1 along h1."""
  dist = math.hypot(*(np.asarray(p1, float) - np.asarray(p0, float)))
  k = dist * (stretch if stretch is not None else 0.39)
  return bezier(np.asarray(p0), p0 + h0 * k, p1 - h1 * k, np.asarray(p1), spacing)


def concat(*parts: np.ndarray) -> np.ndarray:
  """Joins polylines, dropping a repeated junction point."""
  out = [parts[0]]
  for p in parts[1:]:
    if len(p) == 0:
      continue
    if math.hypot(*(out[-1][-1] - p[0])) < 1e-3:
      p = p[1:]
    out.append(p)
  return np.concatenate(out, axis=0)


def extend(xy: np.ndarray, length: float, spacing: float = 0.5) -> np.ndarray:
  """The polyline continued straight beyond its last point by `length` metres."""
  d = xy[-1] - xy[-2] if len(xy) > 1 else np.zeros(2)
  d = d / max(math.hypot(*d), 1e-9)
  n = max(int(length / spacing), 1)
  tail = xy[-1] + d * spacing * np.arange(1, n + 1)[:, None]
  return np.concatenate([xy, tail], axis=0)


def rectangle(center, heading_vec, half_length: float, half_width: float) -> np.ndarray:
  """The closed 5-point outline of an oriented rectangle."""
  u = np.asarray(heading_vec, float)
  n = rot90(u)
  c = np.asarray(center, float)
  corners = [c + u * half_length + n * half_width, c - u * half_length + n * half_width,
             c - u * half_length - n * half_width, c + u * half_length - n * half_width]
  return np.array(corners + [corners[0]])
