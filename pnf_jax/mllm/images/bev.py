"""Bird's-eye-view renderings of a scenario: what the MLLM sees of public WOMD.

Public WOMD has no RGB frames, so the visual prompt is a top-down map of the scene at the
annotated step: the roadgraph by type, traffic-light states at their stop points, every valid
agent as an oriented box coloured by type with a short trail, the request's agents outlined in
red and numbered as the prompt lists them. Lines and trails are rasterised with numpy (every
segment at once); Pillow draws only the per-agent and per-polygon shapes and the labels.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pnf_jax.data import womd_spec
from pnf_jax.mllm.images import codec
from pnf_jax.mllm.images.scene import SceneArrays, ShardScenes
from pnf_jax.mllm.images.source import Images

ORIENTATIONS = ("north_up", "ego_up")

BACKGROUND = (38, 38, 42)
_ROAD_COLOURS = {  # roadgraph_samples/type -> (RGB, line width in px)
    1: ((92, 92, 100), 1), 2: ((92, 92, 100), 1), 3: ((80, 110, 80), 1),
    6: ((200, 200, 200), 1), 7: ((230, 230, 230), 1), 8: ((230, 230, 230), 2),
    9: ((200, 170, 40), 1), 10: ((200, 170, 40), 2), 11: ((230, 190, 40), 1),
    12: ((230, 190, 40), 2), 13: ((230, 190, 40), 2),
    15: ((170, 170, 175), 2), 16: ((170, 170, 175), 2),
}
_POLYGON_COLOURS = {18: (235, 235, 235), 19: (230, 140, 40), 20: (120, 120, 130)}
STOP_SIGN = 17
_AGENT_COLOURS = {1: (70, 130, 230), 2: (70, 200, 90), 3: (240, 150, 40), 4: (160, 160, 160)}
SDC_COLOUR = (60, 220, 230)
HIGHLIGHT = (255, 0, 0)
_LIGHT_COLOURS = {0: (150, 150, 150), 1: (230, 40, 40), 2: (240, 200, 40), 3: (60, 210, 60),
                  4: (230, 40, 40), 5: (240, 200, 40), 6: (60, 210, 60), 7: (230, 40, 40),
                  8: (240, 200, 40)}

# The same tables as arrays indexed by type id, for the vectorised passes.
_ROAD_RGB = np.zeros((womd_spec.NUM_ROADGRAPH_TYPES, 3), np.uint8)
_ROAD_WIDTH = np.zeros(womd_spec.NUM_ROADGRAPH_TYPES, np.int64)
for _t, (_rgb, _w) in _ROAD_COLOURS.items():
  _ROAD_RGB[_t], _ROAD_WIDTH[_t] = _rgb, _w
_AGENT_RGB = np.array([_AGENT_COLOURS.get(t, _AGENT_COLOURS[4])
                       for t in range(womd_spec.NUM_AGENT_TYPES)], np.float64)

LEGEND = ("lanes dark grey lines, road lines white and yellow, road edges light grey, "
          "crosswalks white outlines, speed bumps orange outlines, stop signs red squares, "
          "traffic lights as red/yellow/green dots at their stop lines; vehicles blue, "
          "pedestrians green, cyclists orange, other agents grey, your car cyan, each box with "
          "a fading trail of its last second")


@dataclasses.dataclass(frozen=True)
class BevSettings:
  """How a rendering looks.

  Attributes:
    size_px: the image is size_px x size_px.
    metres_per_pixel: the scale; a VSA image zooms out (never in) until its agents fit.
    orientation: "north_up" (the record's +y up) or "ego_up" (the SDC's heading up).
    trail_s: the history drawn behind every agent (seconds; the records' steps within it).
    label_px: the height of the agent numbers.
  """
  size_px: int = 512
  metres_per_pixel: float = 0.25
  orientation: str = "ego_up"
  trail_s: float = 1.0
  label_px: int = 16

  def __post_init__(self):
    if self.orientation not in ORIENTATIONS:
      raise ValueError(f"bev orientation must be one of {ORIENTATIONS}, got "
                       f"{self.orientation!r}")
    if self.size_px < 32 or self.metres_per_pixel <= 0:
      raise ValueError("bev size_px must be >= 32 and metres_per_pixel > 0")


@dataclasses.dataclass(frozen=True)
class View:
  """World -> pixel: p = size/2 + R (x - centre) / mpp, with the image's y axis pointing down."""
  centre: np.ndarray  # [2]
  up_yaw: float  # the world heading that points up in the image
  metres_per_pixel: float
  size_px: int

  def to_pixels(self, xy: np.ndarray) -> np.ndarray:
    """[..., 2] world metres -> [..., 2] float pixel (column, row)."""
    d = (np.asarray(xy, np.float64) - self.centre) / self.metres_per_pixel
    # Rotate by (pi/2 - up_yaw) so that heading up_yaw points to -row (up).
    a = np.pi / 2 - self.up_yaw
    c, s = np.cos(a), np.sin(a)
    right = c * d[..., 0] - s * d[..., 1]
    up = s * d[..., 0] + c * d[..., 1]
    half = self.size_px / 2
    return np.stack([half + right, half - up], axis=-1)


def _font(px: int):
  return ImageFont.load_default(size=px)


def paint_segments(canvas: np.ndarray, p0: np.ndarray, p1: np.ndarray, colour: np.ndarray,
                    width: np.ndarray) -> None:
  """Draws M segments p0->p1 ([M,2] pixels, colour [M,3], width [M] in {1,2}) at once."""
  if not len(p0):
    return
  size = canvas.shape[0]
  length = np.ceil(np.abs(p1 - p0).max(axis=1)).astype(np.int64) + 1
  length = np.minimum(length, 4 * size)  # a segment longer than the view is clipped below
  seg = np.repeat(np.arange(len(p0)), length)
  start = np.cumsum(length) - length
  t = (np.arange(len(seg)) - start[seg]) / np.maximum(length[seg] - 1, 1)
  pts = p0[seg] + (p1[seg] - p0[seg]) * t[:, None]
  cols, rows = np.floor(pts[:, 0]).astype(np.int64), np.floor(pts[:, 1]).astype(np.int64)
  for dc, dr, need in ((0, 0, 1), (1, 0, 2), (0, 1, 2), (1, 1, 2)):
    keep = width[seg] >= need
    c, r = cols[keep] + dc, rows[keep] + dr
    ok = (c >= 0) & (c < size) & (r >= 0) & (r < size)
    canvas[r[ok], c[ok]] = colour[seg[keep][ok]]


def _polylines(xy: np.ndarray, ids: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Consecutive sample pairs of one polyline: (p0 index, p1 index) arrays."""
  i = np.arange(len(xy) - 1)
  join = ok[:-1] & ok[1:] & (ids[:-1] == ids[1:])
  return i[join], i[join] + 1


def _box_corners(xy: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray
                 ) -> np.ndarray:
  """[N,4,2] corners of oriented boxes (front-left, front-right, rear-right, rear-left)."""
  c, s = np.cos(yaw), np.sin(yaw)
  fwd = np.stack([c, s], -1) * (length / 2)[:, None]
  left = np.stack([-s, c], -1) * (width / 2)[:, None]
  return np.stack([xy + fwd + left, xy + fwd - left, xy - fwd - left, xy - fwd + left], 1)


def view_for(scene: SceneArrays, r: int, step: int, slots: Sequence[int],
             s: BevSettings) -> View:
  """The view of a request: centred on its agents (the SDC when none), zoomed out to fit."""
  sdc = scene.sdc_slot(r)
  sdc_ok = sdc >= 0 and scene.valid[r, sdc, step]
  up = float(scene.yaw[r, sdc, step]) if (s.orientation == "ego_up" and sdc_ok) else np.pi / 2
  slots = [k for k in slots if scene.valid[r, k, step]]
  mpp = s.metres_per_pixel
  if slots:
    xy = scene.xyz[r, slots, step, :2].astype(np.float64)
    lo, hi = xy.min(0), xy.max(0)
    centre = (lo + hi) / 2
    extent = float(np.max(hi - lo)) * np.sqrt(2) + 10.0  # any rotation, plus box margins
    mpp = max(mpp, extent / (0.85 * s.size_px))
  elif sdc_ok:
    centre = scene.xyz[r, sdc, step, :2].astype(np.float64)
  else:
    valid = scene.valid[r, :, step]
    centre = (scene.xyz[r, valid, step, :2].mean(0) if valid.any() else np.zeros(2))
  return View(np.asarray(centre, np.float64), up, float(mpp), s.size_px)


def render(scene: SceneArrays, r: int, step: int, view: View, s: BevSettings,
           highlight: Sequence[int] = ()) -> np.ndarray:
  """[S,S,3] uint8 rendering of record r at history step `step`; `highlight`: slots outlined
  in red and numbered 1.. in that order."""
  size = view.size_px
  canvas = np.empty((size, size, 3), np.uint8)
  canvas[:] = BACKGROUND

  # Roadgraph lines, one vectorised pass for every type that is drawn as a line.
  rt, rv = scene.road_type[r], scene.road_valid[r]
  px = view.to_pixels(scene.road_xyz[r, :, :2])
  i0, i1 = _polylines(px, scene.road_id[r], rv & (_ROAD_WIDTH[rt] > 0))
  order = np.argsort(_ROAD_WIDTH[rt[i0]], kind="stable")  # thick lines (edges, yellow) on top
  i0, i1 = i0[order], i1[order]
  paint_segments(canvas, px[i0], px[i1], _ROAD_RGB[rt[i0]], _ROAD_WIDTH[rt[i0]])

  # Agent trails: segments between consecutive valid history steps, fading with age.
  first = max(0, step - round(s.trail_s / scene.step_seconds))
  hist_ok = scene.valid[r, :, first:step + 1]
  if hist_ok.shape[1] > 1:
    hp = view.to_pixels(scene.xyz[r, :, first:step + 1, :2])  # [A,T,2]
    join = hist_ok[:, :-1] & hist_ok[:, 1:]
    a_idx, t_idx = np.nonzero(join)
    base = _AGENT_RGB[np.clip(scene.agent_type[r, a_idx], 0, womd_spec.NUM_AGENT_TYPES - 1)]
    fade = 0.35 + 0.5 * (t_idx + 1) / max(join.shape[1], 1)
    col = (np.asarray(BACKGROUND) * (1 - fade[:, None]) + base * fade[:, None]).astype(np.uint8)
    paint_segments(canvas, hp[a_idx, t_idx], hp[a_idx, t_idx + 1], col,
                    np.ones(len(a_idx), np.int64))

  img = Image.fromarray(canvas, "RGB")
  draw = ImageDraw.Draw(img)
  # Polygons (crosswalks, speed bumps, driveways): one outline per polyline id.
  poly = rv & np.isin(rt, list(_POLYGON_COLOURS))
  if poly.any():
    ids, start = np.unique(scene.road_id[r][poly], return_index=True)
    pts, types = px[poly], rt[poly]
    bounds = np.append(np.sort(start), poly.sum())
    for a, b in zip(bounds[:-1], bounds[1:]):
      if b - a >= 2 and _near_view(pts[a:b], size):
        draw.polygon([tuple(p) for p in pts[a:b]], outline=_POLYGON_COLOURS[int(types[a])],
                     width=1)
  half = max(2, round(1.0 / view.metres_per_pixel))
  for p in px[rv & (rt == STOP_SIGN)]:
    if _near_view(p[None], size):
      draw.rectangle([p[0] - half, p[1] - half, p[0] + half, p[1] + half], fill=(230, 30, 30))

  # Traffic lights at their stop points, coloured by state.
  lv = scene.light_valid[r, step]
  rad = max(3, round(1.2 / view.metres_per_pixel))
  for p, st in zip(view.to_pixels(scene.light_xyz[r, step, lv, :2]),
                   scene.light_state[r, step, lv]):
    draw.ellipse([p[0] - rad, p[1] - rad, p[0] + rad, p[1] + rad],
                 fill=_LIGHT_COLOURS.get(int(st), _LIGHT_COLOURS[0]), outline=(0, 0, 0))

  # Agents: oriented boxes coloured by type, the SDC in cyan; highlighted ones in red.
  ok = scene.valid[r, :, step]
  slots = np.flatnonzero(ok)
  size_m = scene.size[r, slots, step]
  corners = view.to_pixels(_box_corners(
      scene.xyz[r, slots, step, :2], np.maximum(size_m[:, 0], 0.5),
      np.maximum(size_m[:, 1], 0.5), scene.yaw[r, slots, step]))
  sdc = scene.sdc_slot(r)
  hl = {int(k): i + 1 for i, k in enumerate(highlight)}
  for k, c in zip(slots, corners):
    if not _near_view(c, size):
      continue
    fill = SDC_COLOUR if k == sdc else _AGENT_COLOURS.get(int(scene.agent_type[r, k]),
                                                          _AGENT_COLOURS[4])
    draw.polygon([tuple(p) for p in c], fill=fill, outline=(20, 20, 20))
    front = (c[0] + c[1]) / 2  # a heading tick: centre -> front edge
    centre = c.mean(0)
    draw.line([tuple(centre), tuple(front)], fill=(20, 20, 20), width=1)
  font = _font(s.label_px)
  outlines = {int(k): (c.min(0) - 3, c.max(0) + 3) for k, c in zip(slots, corners)
              if int(k) in hl}
  for lo, hi in outlines.values():
    draw.rectangle([lo[0], lo[1], hi[0], hi[1]], outline=HIGHLIGHT, width=3)
  taken: list[tuple[float, float, float, float]] = []
  for k in highlight:  # in number order: earlier numbers get the first choice of place
    if int(k) not in outlines:
      continue
    lo, hi = outlines[int(k)]
    label = str(hl[int(k)])
    w, h = _text_size(draw, label, font)
    # Beside a corner of the outline, the first place that covers no earlier label.
    places = [(hi[0] + 2, lo[1] - h), (lo[0] - w - 2, lo[1] - h), (hi[0] + 2, hi[1]),
              (lo[0] - w - 2, hi[1])]
    x, y = next((p for p in places if not any(_overlap((p[0], p[1], p[0] + w, p[1] + h), t)
                                             for t in taken)), places[0])
    taken.append((x, y, x + w, y + h))
    draw.rectangle([x, y, x + w, y + h], fill=(255, 255, 255))
    draw.text((x + 2, y + 1), label, fill=HIGHLIGHT, font=font, anchor="lt")
  return np.asarray(img)


def _text_size(draw, text: str, font) -> tuple[float, float]:
  box = draw.textbbox((0, 0), text, font=font, anchor="lt")
  return box[2] - box[0] + 4, box[3] - box[1] + 2


def _overlap(a, b) -> bool:
  return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _near_view(pts: np.ndarray, size: int) -> bool:
  return bool(((pts > -size) & (pts < 2 * size)).all(-1).any())


def _orientation_words(s: BevSettings) -> str:
  return "your car's heading up" if s.orientation == "ego_up" else "north up"


class BevImages:
  """Image source: one rendering per request (VSA: its agents numbered; SC: centred on the
  SDC), for WOMD-format records (real or synthetic)."""

  name = "bev"

  def __init__(self, settings: BevSettings = BevSettings(), *, scenes: ShardScenes | None = None,
               max_bytes: int = 0, max_side: int = 0):
    self.settings = settings
    self.scenes = scenes or ShardScenes()
    self.max_bytes, self.max_side = max_bytes, max_side

  def _describe(self, view: View, what: str) -> str:
    across = view.metres_per_pixel * view.size_px
    return (f"Image 1 is a rendered top-down map of the scene now (a drawing from the map and "
            f"the tracked objects, not a photo), {_orientation_words(self.settings)}, "
            f"{across:.0f} m across ({view.metres_per_pixel:.2f} m per pixel): {LEGEND}. {what}")

  def vsa_images(self, shard: str, record: int, scenario_id: str, slots: Sequence[int],
                 step: int) -> Images:
    del scenario_id
    scene = self.scenes.get(shard)
    view = view_for(scene, record, step, slots, self.settings)
    rgb = render(scene, record, step, view, self.settings, highlight=slots)
    n = len(slots)
    what = (f"The {n} agents of the list are outlined in red and labelled 1 to {n}." if n > 1
            else "The agent of the list is outlined in red and labelled 1.")
    return Images((codec.encode_within(rgb, self.max_bytes, self.max_side),),
                  self._describe(view, what))

  def sc_images(self, shard: str, record: int, scenario_id: str, step: int) -> Images:
    del scenario_id
    scene = self.scenes.get(shard)
    view = view_for(scene, record, step, (), self.settings)
    rgb = render(scene, record, step, view, self.settings)
    what = ("It is centred on your car. It shows the road layout and the traffic, not the "
            "weather or the light: answer those UNSURE unless the map implies them.")
    return Images((codec.encode_within(rgb, self.max_bytes, self.max_side),),
                  self._describe(view, what))
