"""Where boxes appear in a calibrated camera: projection, clipping, occlusion, camera choice.

A box is seen in a camera frame when all 8 corners lie beyond the near plane, at least half
of its projected 2-D box lies inside the image, the visible 2-D box is at least `min_box_px`
on its shorter side, its centre is within `max_distance_m` of the camera, and at most
`max_occluded` of its 2-D box is covered by the 2-D boxes of nearer boxes (a depth test at the
resolution of a coarse raster). Each agent is shown in the camera where its visible 2-D box is
largest.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pnf_jax.mllm.images.camera_rig import Camera

# Corner order of `box_corners`: (+-length/2, +-width/2, +-height/2) in the box frame.
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (1.0, -1.0) for sy in (1.0, -1.0)
                          for sz in (1.0, -1.0)])



def box_corners(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
  """The 8 corners of N boxes.

  Args:
    center: [N,3] box centres (z at half height).
    size: [N,3] length (along the heading), width, height.
    yaw: [N] heading, rad, from +x towards +y.

  Returns:
    [N,8,3] corners in the frame of `center`, in `_CORNER_SIGNS` order.
  """
  center = np.asarray(center, np.float64)
  local = 0.5 * np.asarray(size, np.float64)[:, None, :] * _CORNER_SIGNS  # [N,8,3]
  yaw = np.asarray(yaw, np.float64)
  cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
  x = cos * local[..., 0] - sin * local[..., 1]
  y = sin * local[..., 0] + cos * local[..., 1]
  return center[:, None, :] + np.stack([x, y, local[..., 2]], axis=-1)


def global_to_camera(camera: Camera, ego_to_global: np.ndarray) -> np.ndarray:
  """[4,4] transform from the global frame to `camera`'s frame at ego pose `ego_to_global`."""
  return np.linalg.inv(np.asarray(ego_to_global, np.float64) @ camera.sensor_to_ego)


def project_boxes(camera: Camera, ego_to_global: np.ndarray,
                  corners_global: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Pinhole projection of box corners.

  Args:
    camera: the camera.
    ego_to_global: [4,4] ego pose of the frame.
    corners_global: [N,8,3] corners in the global frame.

  Returns:
    uv: [N,8,2] pixel coordinates (NaN for corners at or behind the camera plane).
    depth: [N,8] distance along the optical axis (m).
  """
  t = global_to_camera(camera, ego_to_global)
  points = np.asarray(corners_global, np.float64) @ t[:3, :3].T + t[:3, 3]  # [N,8,3]
  depth = points[..., 2]
  pixels = points @ camera.intrinsics.T
  in_front = depth > 0
  uv = pixels[..., :2] / np.where(in_front, depth, 1.0)[..., None]
  return np.where(in_front[..., None], uv, np.nan), depth


@dataclasses.dataclass(frozen=True)
class BoxViews:
  """How N boxes appear in one camera frame.

  Attributes:
    usable: [N] bool, every corner lies beyond the near plane (and the box is valid).
    full_box: [N,4] x0, y0, x1, y1 of the projected corners, unclipped (NaN when not usable).
    box: [N,4] `full_box` clipped to the image (0 when not usable).
    visible_fraction: [N] clipped area / unclipped area (0 when not usable).
    near_depth: [N] smallest corner depth (m).
    distance: [N] camera centre to box centre (m).
  """
  usable: np.ndarray
  full_box: np.ndarray
  box: np.ndarray
  visible_fraction: np.ndarray
  near_depth: np.ndarray
  distance: np.ndarray


def _area(box: np.ndarray) -> np.ndarray:
  """[...,4] x0, y0, x1, y1 -> [...] area (0 for empty boxes)."""
  return np.maximum(box[..., 2] - box[..., 0], 0) * np.maximum(box[..., 3] - box[..., 1], 0)


def view_boxes(camera: Camera, ego_to_global: np.ndarray, corners_global: np.ndarray,
               near_plane_m: float = 0.1) -> BoxViews:
  """Projects N boxes ([N,8,3] global corners) into one camera frame; see `BoxViews`."""
  uv, depth = project_boxes(camera, ego_to_global, corners_global)
  usable = (depth > near_plane_m).all(axis=1)
  with np.errstate(invalid="ignore"):
    full_box = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=-1)  # [N,4]
  full_box = np.where(usable[:, None], full_box, np.nan)
  limits = np.array([camera.width, camera.height, camera.width, camera.height], np.float64)
  box = np.where(usable[:, None], np.clip(np.nan_to_num(full_box), 0, limits), 0.0)
  full_area = np.where(usable, _area(np.nan_to_num(full_box)), 0.0)
  visible = np.where(full_area > 0, _area(box) / np.where(full_area > 0, full_area, 1.0), 0.0)
  t = global_to_camera(camera, ego_to_global)
  centres = np.asarray(corners_global, np.float64).mean(axis=1) @ t[:3, :3].T + t[:3, 3]
  return BoxViews(usable=usable, full_box=full_box, box=box, visible_fraction=visible,
                  near_depth=depth.min(axis=1), distance=np.linalg.norm(centres, axis=-1))


def occluded_fraction(views: BoxViews, candidates: np.ndarray, width: int, height: int,
                      cell_px: int = 8) -> np.ndarray:
  """Share of each candidate's 2-D box covered by the 2-D boxes of nearer boxes.

  The image is rasterised into cells of `cell_px` (a cell belongs to a box when its centre
  does); a box is nearer when its nearest corner is. Boxes crossing the near plane are not
  projected and so occlude nothing.

  Args:
    views: the N boxes in one camera frame.
    candidates: [M] indices into the N boxes.
    width, height: image size (pixels).
    cell_px: cell side (pixels).

  Returns:
    [M] covered fraction in [0, 1] (0 for a candidate whose box covers no cell centre).
  """
  xs = (np.arange(math.ceil(width / cell_px)) + 0.5) * cell_px
  ys = (np.arange(math.ceil(height / cell_px)) + 0.5) * cell_px
  box = np.where(views.usable[:, None], views.box, 0.0)
  in_x = (xs >= box[:, 0:1]) & (xs < box[:, 2:3])  # [N,GX]
  in_y = (ys >= box[:, 1:2]) & (ys < box[:, 3:4])  # [N,GY]
  covered = np.zeros(len(candidates))
  for m, i in enumerate(np.asarray(candidates, np.int64)):
    cols, rows = in_x[i], in_y[i]
    nearer = views.usable & (views.near_depth < views.near_depth[i])
    if not cols.any() or not rows.any() or not nearer.any():
      continue
    # cells[r, c] = number of nearer boxes covering cell (r, c) of the candidate's box.
    cells = (in_y[nearer][:, rows].T.astype(np.float32)
             @ in_x[nearer][:, cols].astype(np.float32))
    covered[m] = np.mean(cells > 0)
  return covered


@dataclasses.dataclass(frozen=True)
class VisibilityRules:
  """When a box counts as seen in a camera frame.

  Attributes:
    near_plane_m: every corner must be farther along the optical axis than this.
    min_visible_fraction: share of the projected 2-D box that must lie inside the image.
    max_occluded: largest share of the 2-D box that nearer boxes may cover.
    min_box_px: smallest shorter side of the visible 2-D box (pixels).
    max_distance_m: largest camera-to-box-centre distance.
    occlusion_cell_px: cell side of the occlusion raster (pixels).
  """
  near_plane_m: float = 0.1
  min_visible_fraction: float = 0.5
  max_occluded: float = 0.6
  min_box_px: float = 24.0
  max_distance_m: float = 50.0
  occlusion_cell_px: int = 8


@dataclasses.dataclass(frozen=True)
class AgentViews:
  """How M candidate boxes appear in one camera frame (all other boxes may occlude them).

  Attributes:
    seen: [M] bool, the box passes every `VisibilityRules` test.
    box: [M,4] x0, y0, x1, y1 visible 2-D box (pixels, clipped to the image).
    area: [M] area of `box` (pixels^2).
    visible_fraction, occluded_fraction, distance: [M], the quantities the rules test.
  """
  seen: np.ndarray
  box: np.ndarray
  area: np.ndarray
  visible_fraction: np.ndarray
  occluded_fraction: np.ndarray
  distance: np.ndarray


def agent_views(camera: Camera, ego_to_global: np.ndarray, center: np.ndarray,
                size: np.ndarray, yaw: np.ndarray, valid: np.ndarray, candidates: np.ndarray,
                rules: VisibilityRules = VisibilityRules()) -> AgentViews:
  """Tests candidate boxes against one camera frame.

  Args:
    camera, ego_to_global: the camera and the ego pose of the frame.
    center, size, yaw, valid: [N,3], [N,3], [N], [N] every box of the step (global frame);
      all valid boxes may occlude.
    candidates: [M] indices into the N boxes.
    rules: the visibility tests.

  Returns:
    The candidates' `AgentViews`.
  """
  candidates = np.asarray(candidates, np.int64)
  views = view_boxes(camera, ego_to_global, box_corners(center, size, yaw), rules.near_plane_m)
  views = dataclasses.replace(views, usable=views.usable & np.asarray(valid, bool))
  occluded = occluded_fraction(views, candidates, camera.width, camera.height,
                               rules.occlusion_cell_px)
  box = np.where(views.usable[candidates, None], views.box[candidates], 0.0)
  shorter = np.minimum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
  visible = np.where(views.usable[candidates], views.visible_fraction[candidates], 0.0)
  distance = views.distance[candidates]
  seen = (views.usable[candidates] & (visible >= rules.min_visible_fraction)
          & (shorter >= rules.min_box_px) & (distance <= rules.max_distance_m)
          & (occluded <= rules.max_occluded))
  return AgentViews(seen=seen, box=box, area=_area(box), visible_fraction=visible,
                    occluded_fraction=occluded, distance=distance)


def choose_cameras(seen: np.ndarray, area: np.ndarray) -> np.ndarray:
  """Per agent, the camera with the largest visible 2-D box among those that see it.

  Args:
    seen: [C,M] bool, camera c sees agent m.
    area: [C,M] visible 2-D box area.

  Returns:
    [M] camera index (ties: the first camera), -1 where no camera sees the agent.
  """
  seen = np.asarray(seen, bool)
  if seen.shape[0] == 0:
    return np.full(seen.shape[1], -1, np.int64)
  best = np.argmax(np.where(seen, area, -1.0), axis=0)
  return np.where(seen.any(axis=0), best, -1)
