"""Scene pictures: frames placed back in the world, modes where they belong, answers decoded."""

import numpy as np
import pytest

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import womd_spec
from pnf_jax.mllm import encode, vocab
from pnf_jax.mllm.images import bev
from pnf_jax.viz import scene

LAYOUT = batch_lib.BatchLayout(num_targets=2, num_agents=4, num_polylines=3,
                               points_per_polyline=4,
                               agent_multihot_dim=vocab.AGENT_MULTIHOT_DIM,
                               scene_multihot_dim=vocab.SCENE_MULTIHOT_DIM)
VEHICLE_ANSWERS = {"signal": "TURN SIGNAL", "turn": "YES", "stop": "NO"}


def _batch():
  """Two scenarios; in the first, target 0 (slot 5, a vehicle) is at (10, 5) heading +y and
  drives 1 m per step along its +x; target 1 is padding."""
  b = batch_lib.random_batch(LAYOUT, 2, seed=1)
  b.targets.valid[0] = [True, False]
  b.targets.slot[0, 0] = 5
  b.targets.type[0, 0] = 1
  b.targets.frame_origin[0, 0] = (10.0, 5.0)
  b.targets.frame_heading[0, 0] = np.pi / 2
  f = b.targets.future_xy.shape[2]
  b.targets.future_xy[0, 0] = np.stack([np.arange(1, f + 1), np.zeros(f)], -1)
  b.targets.future_valid[0, 0] = True
  b.tracks.trajectory[0, 5, :, :2] = (10.0, 5.0)
  b.tracks.trajectory[0, 5, :, 4] = np.pi / 2
  b.tracks.valid[0, 5] = True
  b.tracks.object_type[0, 5] = 1
  b.mllm.agent_multihot[:] = 0
  b.mllm.agent_multihot[0, 0, 0] = encode.encode_agent("vehicle", VEHICLE_ANSWERS)
  b.mllm.scene_multihot[0] = encode.encode_scene({"weather": "RAINY"})
  b.scenario_id[:] = 0
  b.scenario_id[0, :3] = np.frombuffer(b"abc", np.uint8)
  return b


def _outputs(b):
  """Mode 0 is the ground truth; the other five are shifted sideways in the target frame."""
  t, f = b.targets.future_xy.shape[1:3]
  modes = np.repeat(b.targets.future_xy[:, :, None], 6, axis=2).copy()
  modes[:, :, 1:, :, 1] += np.arange(1, 6)[None, None, :, None] * 3.0
  scores = np.tile(np.array([0.5, 0.2, 0.1, 0.1, 0.05, 0.05], np.float32), (2, t, 1))
  return modes, scores


def test_a_batch_row_becomes_a_picture_in_the_global_frame():
  b = _batch()
  modes, scores = _outputs(b)
  picture = scene.from_batch(b, 0, modes, scores, womd_spec.WOMD_TIMING)
  assert picture.scenario_id == "abc" and len(picture.targets) == 1
  target = picture.targets[0]
  assert target.slot == 5 and target.object_type == 1
  # +x of a frame heading +y is the world's +y: the future runs up from (10, 5).
  np.testing.assert_allclose(target.future_xy[:3], [[10, 6], [10, 7], [10, 8]], atol=1e-5)
  np.testing.assert_allclose(target.modes[0], target.future_xy, atol=1e-5)
  np.testing.assert_allclose(target.modes[1, 0], [10 - 3.0, 6], atol=1e-5)  # frame +y: world -x
  assert target.min_ade() == pytest.approx(0.0, abs=1e-5)
  assert target.answers == {**{q.name: vocab.UNSURE for q in vocab.VEHICLE.questions},
                            **VEHICLE_ANSWERS}
  lines = scene.panel_lines(picture)
  assert "1. vehicle: minADE 0.00 m" in lines and "   signal: TURN SIGNAL" in lines
  assert "   weather: RAINY" in lines
  assert picture.scene.xyz.shape == (1, 128, womd_spec.WOMD_TIMING.num_history, 3)


def test_the_modes_end_where_the_view_places_them_in_their_time_colour():
  b = _batch()
  modes, scores = _outputs(b)
  picture = scene.from_batch(b, 0, modes, scores, womd_spec.WOMD_TIMING)
  settings = bev.BevSettings(size_px=256)
  rgb = scene.draw_scene(picture, settings, panel_px=200)
  assert rgb.shape == (256, 256 + 200, 3)
  view = scene.fit_view(picture, settings)
  last = scene.time_colours(modes.shape[3])[-1]
  for k in range(2, 6):  # the modes off the ground truth's line
    col, row = np.round(view.to_pixels(picture.targets[0].modes[k, -1])).astype(int)
    assert 0 <= col < 256 and 0 <= row < 256
    np.testing.assert_array_equal(rgb[row, col], last)
  # The first target heads up in its picture: its future runs to smaller rows.
  start, end = view.to_pixels(picture.targets[0].future_xy[[0, -1]])
  assert end[1] < start[1] - 50 and abs(end[0] - start[0]) < 1
  titled = scene.with_title(rgb, "run")
  both = scene.side_by_side([titled, rgb])
  assert both.shape[0] == titled.shape[0] and both.shape[1] == 2 * rgb.shape[1] + 6
