"""One scenario and its forecasts as a picture: the map layer, the futures, the MLLM's answers.

The map layer is the MLLM's own bird's-eye-view renderer (`mllm.images.bev.render`: roadgraph
by type, traffic lights, agent boxes with their trails, the targets outlined in red and
numbered), fed from an evaluation batch rather than a shard: the polylines each target's
encoder saw, moved back to the global frame, and the agents' tracks. Over it: each target's
ground-truth future (white) and its predicted modes, each point coloured by its time ahead,
the modes' probabilities at their ends. Beside it, a panel: per target its type, minADE over
the modes and the MLLM's answers (decoded from the multi-hots the model was given), then the
scene's answers. All numpy and Pillow, no plotting library.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import frames, womd_spec
from pnf_jax.mllm import encode
from pnf_jax.mllm.images import bev
from pnf_jax.mllm.images.scene import SceneArrays

TYPE_NAMES = {1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
GROUND_TRUTH = (255, 255, 255)
# Time ahead -> colour: from yellow (now) through orange and red to violet (the horizon).
_TIME_STOPS = np.array([[255, 230, 60], [250, 140, 30], [220, 40, 80], [150, 60, 220]],
                       np.float64)
PANEL_BACKGROUND = (250, 250, 250)
PANEL_TEXT = (20, 20, 20)


@dataclasses.dataclass
class TargetForecast:
  """One target of a picture, global frame (metres).

  Attributes:
    slot: the target's agent slot in the scenario (its track in `ScenePicture.scene`).
    object_type: WOMD state/type.
    future_xy: [F,2] ground truth, with future_valid [F] bool.
    modes: [K,F,2] predicted modes, with scores [K].
    answers: the MLLM's answers about the target ({} when it was not asked).
  """
  slot: int
  object_type: int
  future_xy: np.ndarray
  future_valid: np.ndarray
  modes: np.ndarray
  scores: np.ndarray
  answers: dict[str, str]

  def min_ade(self) -> float:
    """The smallest mean displacement of a mode over the valid future steps (NaN if none)."""
    if not self.future_valid.any():
      return float("nan")
    err = np.linalg.norm(self.modes[:, self.future_valid] - self.future_xy[self.future_valid],
                         axis=-1)
    return float(err.mean(axis=1).min())


@dataclasses.dataclass
class ScenePicture:
  """What a picture shows: one scenario (`scene`, a one-record SceneArrays whose current step
  is `current_step`), its targets' forecasts and the scene's MLLM answers."""
  scenario_id: str
  scene: SceneArrays
  current_step: int
  targets: list[TargetForecast]
  scene_answers: dict[str, str]
  seconds_per_future_step: float


def from_batch(batch: batch_lib.Batch, b: int, trajectories: np.ndarray, scores: np.ndarray,
               timing: womd_spec.Timing) -> ScenePicture:
  """Row b of a host evaluation batch (with its tracks) and the model's output for it
  (trajectories [B,T,K,F,2] in the target frames, scores [B,T,K]) -> a ScenePicture."""
  t_ok = np.asarray(batch.targets.valid[b], bool)
  origin = np.asarray(batch.targets.frame_origin[b:b + 1])
  heading = np.asarray(batch.targets.frame_heading[b:b + 1])

  def to_global(xy):  # [T,...,2] in the target frames
    return np.asarray(frames.to_global(np.asarray(xy)[None], origin, heading, np))[0]

  h = timing.current_index + 1
  tracks = batch.tracks
  traj = np.asarray(tracks.trajectory[b])  # [N,G,7]
  col = {name: i for i, name in enumerate(batch_lib.TRACK_FEATURES)}
  n = traj.shape[0]
  xyz = np.zeros((1, n, h, 3), np.float32)
  xyz[0, :, :, :2] = traj[:, :h, [col["x"], col["y"]]]
  size = np.zeros((1, n, h, 3), np.float32)
  size[0, :, :, :2] = traj[:, :h, [col["length"], col["width"]]]

  # The map: every valid target's polylines (each a polyline of its own), globally placed.
  rg = batch.roadgraph
  _, p, l = rg.type.shape[1:]
  road_xy = to_global(np.asarray(rg.features[b])[..., :2])[t_ok].reshape(-1, 2)
  road_xyz = np.concatenate([road_xy, np.zeros((len(road_xy), 1))], 1).astype(np.float32)
  road_id = np.repeat(np.arange(t_ok.sum() * p, dtype=np.int32), l)
  road_type = np.asarray(rg.type[b])[t_ok].reshape(-1)
  road_valid = np.asarray(rg.valid[b])[t_ok].reshape(-1)

  # Traffic lights: the same lights in every target's frame; the first target's, placed back.
  tl = batch.traffic_lights
  first = int(np.flatnonzero(t_ok)[0]) if t_ok.any() else 0
  light_xy = to_global(np.asarray(tl.features[b])[..., :2])[first]  # [H,S,2]
  light_xyz = np.concatenate([light_xy, np.zeros(light_xy.shape[:-1] + (1,))], -1)
  is_target = np.zeros((1, n), bool)
  is_target[0, np.asarray(batch.targets.slot[b])[t_ok]] = True
  scene = SceneArrays(
      scenario_ids=[batch.scenario_ids()[b]],
      agent_type=np.asarray(tracks.object_type[b:b + 1], np.int32),
      is_sdc=np.zeros((1, n), bool), is_target=is_target,
      xyz=xyz, size=size, yaw=traj[None, :, :h, col["heading"]].astype(np.float32),
      valid=np.asarray(tracks.valid[b:b + 1, :, :h], bool),
      road_xyz=road_xyz[None], road_type=road_type[None].astype(np.int8),
      road_id=road_id[None], road_valid=road_valid[None],
      light_xyz=light_xyz[None].astype(np.float32),
      light_state=np.asarray(tl.state[b, first:first + 1], np.int32),
      light_valid=np.asarray(tl.valid[b, first:first + 1], bool),
      step_seconds=timing.step_seconds)

  future = to_global(np.asarray(batch.targets.future_xy[b]))  # [T,F,2]
  modes = to_global(np.asarray(trajectories[b]))  # [T,K,F,2]
  agent_rows = np.asarray(batch.mllm.agent_multihot[b])  # [T,A,D_a]; context slot 0: the target
  targets = []
  for t in np.flatnonzero(t_ok):
    answers = encode.decode_agent(agent_rows[t, 0])[1] if agent_rows.shape[-1] else {}
    targets.append(TargetForecast(
        slot=int(batch.targets.slot[b, t]), object_type=int(batch.targets.type[b, t]),
        future_xy=future[t], future_valid=np.asarray(batch.targets.future_valid[b, t], bool),
        modes=modes[t], scores=np.asarray(scores[b, t], np.float64), answers=answers))
  scene_row = np.asarray(batch.mllm.scene_multihot[b, first])  # every target's: the scene's
  return ScenePicture(
      scenario_id=scene.scenario_ids[0], scene=scene, current_step=h - 1, targets=targets,
      scene_answers=encode.decode_scene(scene_row) if scene_row.shape[-1] else {},
      # The batch's future window spans the records' future, maybe at a coarser rate.
      seconds_per_future_step=timing.num_future * timing.step_seconds / future.shape[-2])


def time_colours(num_steps: int) -> np.ndarray:
  """[num_steps,3] uint8: the colour of each future step, near to far."""
  x = np.linspace(0, len(_TIME_STOPS) - 1, num_steps)
  lo = np.minimum(np.floor(x).astype(int), len(_TIME_STOPS) - 2)
  w = (x - lo)[:, None]
  return ((1 - w) * _TIME_STOPS[lo] + w * _TIME_STOPS[lo + 1]).round().astype(np.uint8)


def fit_view(picture: ScenePicture, settings: bev.BevSettings, margin_m: float = 6.0) -> bev.View:
  """The view holding every target now, its ground truth and its modes, with the first target
  heading up; never zoomed in past `settings.metres_per_pixel`."""
  scene, now = picture.scene, picture.current_step
  pts = [scene.xyz[0, t.slot, now, :2][None] for t in picture.targets]
  pts += [t.future_xy[t.future_valid] for t in picture.targets]
  pts += [t.modes.reshape(-1, 2) for t in picture.targets]
  pts = np.concatenate(pts, 0) if pts else np.zeros((1, 2))
  pts = pts[np.isfinite(pts).all(-1)]
  up = (float(scene.yaw[0, picture.targets[0].slot, now]) if picture.targets else np.pi / 2)
  unit = bev.View(np.zeros(2), up, 1.0, 0)  # rotation only: metres in the view's axes
  local = unit.to_pixels(pts) if len(pts) else np.zeros((1, 2))
  lo, hi = local.min(0), local.max(0)
  centre_local = (lo + hi) / 2
  # Back from the view's axes to the world: invert the rotation of View.to_pixels.
  a = np.pi / 2 - up
  right, down = centre_local
  cx = np.cos(a) * right + np.sin(a) * (-down)
  cy = -np.sin(a) * right + np.cos(a) * (-down)
  extent = float(np.max(hi - lo)) + 2 * margin_m
  mpp = max(settings.metres_per_pixel, extent / settings.size_px)
  return bev.View(np.array([cx, cy]), up, mpp, settings.size_px)


def _font(px: int):
  return ImageFont.load_default(size=px)


def draw_scene(picture: ScenePicture, settings: bev.BevSettings = bev.BevSettings(),
               title: str = "", panel_px: int = 300) -> np.ndarray:
  """[S + title, S + panel_px, 3] uint8: the map with the forecasts, and the answer panel."""
  view = fit_view(picture, settings)
  slots = [t.slot for t in picture.targets]
  rgb = bev.render(picture.scene, 0, picture.current_step, view, settings,
                   highlight=slots).copy()
  # Every mode's segments in one vectorised pass, the likeliest mode of each target last (on
  # top); segment i of a mode ends at future step i, in that step's colour. The ends, labels
  # and ground truths are Pillow's, over them.
  p0, p1, colour, ends, lines = [], [], [], [], []
  for target in picture.targets:
    now = view.to_pixels(picture.scene.xyz[0, target.slot, picture.current_step, :2])
    colours = time_colours(target.modes.shape[1])
    for k in np.argsort(target.scores):
      pts = np.concatenate([now[None], view.to_pixels(target.modes[k])], 0)
      p0.append(pts[:-1])
      p1.append(pts[1:])
      colour.append(colours)
      ends.append((pts[-1], tuple(int(c) for c in colours[-1]), f"{target.scores[k]:.2f}"))
    lines.append(np.concatenate([now[None], view.to_pixels(target.future_xy[
        target.future_valid])], 0))
  if p0:
    p0, p1 = np.concatenate(p0), np.concatenate(p1)
    bev.paint_segments(rgb, p0, p1, np.concatenate(colour), np.full(len(p0), 2))
  img = Image.fromarray(rgb, "RGB")
  draw = ImageDraw.Draw(img)
  font = _font(max(10, settings.label_px - 4))
  for end, fill, label in ends:
    draw.ellipse([end[0] - 3, end[1] - 3, end[0] + 3, end[1] + 3], fill=fill)
    draw.text((end[0] + 4, end[1] - 6), label, fill=(255, 255, 255), font=font)
  for gt in lines:  # the target now, then its valid ground truth
    if len(gt) > 2:
      draw.line([tuple(p) for p in gt], fill=GROUND_TRUTH, width=2)
    if len(gt) > 1:
      draw.ellipse([gt[-1][0] - 3, gt[-1][1] - 3, gt[-1][0] + 3, gt[-1][1] + 3],
                   outline=GROUND_TRUTH, width=2)
  scene_img = np.asarray(img)
  panel = _panel(picture, scene_img.shape[0], panel_px, settings.label_px)
  body = np.concatenate([scene_img, panel], axis=1)
  return with_title(body, title) if title else body


def panel_lines(picture: ScenePicture) -> list[str]:
  """The panel's text, line by line."""
  horizon = picture.seconds_per_future_step * (picture.targets[0].modes.shape[1]
                                               if picture.targets else 0)
  lines = [picture.scenario_id, f"white: ground truth; modes coloured by time, 0 to "
           f"{horizon:g} s ahead; numbers: mode probabilities", ""]
  for i, t in enumerate(picture.targets, 1):
    lines.append(f"{i}. {TYPE_NAMES.get(t.object_type, 'agent')}: minADE {t.min_ade():.2f} m")
    if t.answers:
      lines += [f"   {q}: {a}" for q, a in t.answers.items()]
    else:
      lines.append("   (no MLLM answers)")
  if picture.scene_answers:
    lines += ["", "scene:"] + [f"   {q}: {a}" for q, a in picture.scene_answers.items()]
  return lines


def _panel(picture: ScenePicture, height: int, width: int, label_px: int) -> np.ndarray:
  img = Image.new("RGB", (width, height), PANEL_BACKGROUND)
  draw = ImageDraw.Draw(img)
  font = _font(max(10, label_px - 4))
  y = 6
  for line in panel_lines(picture):
    for part in _wrap(draw, line, font, width - 12):
      if y > height - 14:
        draw.text((6, y), "...", fill=PANEL_TEXT, font=font)
        return np.asarray(img)
      draw.text((6, y), part, fill=PANEL_TEXT, font=font)
      y += label_px
  # The time colours, as a bar along the bottom.
  colours = time_colours(width - 12)
  bar = np.asarray(img).copy()
  bar[height - 12:height - 4, 6:width - 6] = colours[None]
  return bar


def _wrap(draw, text: str, font, width: int) -> list[str]:
  indent = text[:len(text) - len(text.lstrip())]
  words, lines, line = text.split(), [], ""
  for w in words:
    candidate = f"{line} {w}" if line else indent + w
    if line and draw.textlength(candidate, font=font) > width:
      lines.append(line)
      candidate = indent + "  " + w
    line = candidate
  return lines + [line] if line or not lines else lines


def with_title(rgb: np.ndarray, title: str, px: int = 16) -> np.ndarray:
  """The image with a title strip above it."""
  strip = Image.new("RGB", (rgb.shape[1], px + 8), PANEL_BACKGROUND)
  ImageDraw.Draw(strip).text((6, 4), title, fill=PANEL_TEXT, font=_font(px))
  return np.concatenate([np.asarray(strip), rgb], axis=0)


def side_by_side(images: Sequence[np.ndarray], gap_px: int = 6) -> np.ndarray:
  """Images of equal height (pad otherwise) next to each other, a light gap between them."""
  h = max(i.shape[0] for i in images)
  parts = []
  for i, im in enumerate(images):
    if im.shape[0] < h:
      pad = np.full((h - im.shape[0],) + im.shape[1:], PANEL_BACKGROUND, np.uint8)
      im = np.concatenate([im, pad], 0)
    if i:
      parts.append(np.full((h, gap_px, 3), PANEL_BACKGROUND, np.uint8))
    parts.append(im)
  return np.concatenate(parts, axis=1)
