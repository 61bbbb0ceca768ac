"""Rendered top-down images, image bytes and image tokens: known geometry on scenes built here,
and the real WOMD record when shared/ has it."""

import os

import numpy as np
import pytest

from pnf_jax.mllm import config, prompts
from pnf_jax.mllm.annotate import plan_requests, read_shard_arrays
from pnf_jax.mllm.images import bev, codec, create, scene, tokens

WOMD = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "fixtures", "womd",
                    "motion_data_one_example.tfrecord")


def tiny_scene(xy, yaw, types=None, sdc=0) -> scene.SceneArrays:
  """One record; agent k at xy[k] (constant over the history) with heading yaw[k]."""
  a, h = 128, 11
  n = len(xy)
  xyz = np.zeros((1, a, h, 3), np.float32)
  xyz[0, :n, :, :2] = np.asarray(xy, np.float32)[:, None]
  size = np.zeros((1, a, h, 3), np.float32)
  size[0, :n] = (4.0, 2.0, 1.5)
  yaws = np.zeros((1, a, h), np.float32)
  yaws[0, :n] = np.asarray(yaw, np.float32)[:, None]
  valid = np.zeros((1, a, h), bool)
  valid[0, :n] = True
  agent_type = np.zeros((1, a), np.int32)
  agent_type[0, :n] = types if types is not None else 1
  is_sdc = np.zeros((1, a), bool)
  is_sdc[0, sdc] = True
  road = np.zeros((1, 4, 3), np.float32)
  return scene.SceneArrays(
      ["s0"], agent_type, is_sdc, np.zeros((1, a), bool), xyz, size, yaws, valid, road,
      np.zeros((1, 4), np.int32), np.zeros((1, 4), np.int32), np.zeros((1, 4), bool),
      np.zeros((1, h, 16, 3), np.float32), np.zeros((1, h, 16), np.int32),
      np.zeros((1, h, 16), bool))


class _Fixed:
  def __init__(self, s):
    self.s = s

  def get(self, path):
    del path
    return self.s


def _red(rgb):
  return (rgb[..., 0] == 255) & (rgb[..., 1] == 0) & (rgb[..., 2] == 0)


@pytest.mark.parametrize("orientation,expect", [("ego_up", (256, 216)), ("north_up", (296, 256))])
def test_an_agent_ahead_lands_where_it_must(orientation, expect):
  # The SDC at the origin heading +x; agent 1 10 m ahead of it; agent 2 10 m behind.
  s = tiny_scene([(0, 0), (10, 0), (-10, 0)], [0, 0, 0])
  cfg = bev.BevSettings(orientation=orientation)
  view = bev.View(np.zeros(2), 0.0 if orientation == "ego_up" else np.pi / 2, 0.25, 512)
  rgb = bev.render(s, 0, 10, view, cfg, highlight=[1])
  col, row = expect
  patch = rgb[row - 2:row + 3, col - 2:col + 3].reshape(-1, 3)
  assert (patch == bev._AGENT_COLOURS[1]).all(-1).sum() >= 15  # the box, vehicle blue
  assert (rgb[254:259, 254:259].reshape(-1, 3) == bev.SDC_COLOUR).all(-1).sum() >= 15
  red = _red(rgb)
  rows, cols = np.nonzero(red)
  # The red outline surrounds agent 1 only (its label sits beside it), never agent 2.
  assert abs(np.median(rows) - row) < 14 and abs(np.median(cols) - col) < 14
  other = (512 - row, 512 - col)
  assert not red[other[0] - 12:other[0] + 12, other[1] - 12:other[1] + 12].any()


def test_vsa_view_zooms_out_to_fit_and_numbers_in_order():
  s = tiny_scene([(0, 0), (150, 0), (-150, 0)], [0, 0, 0])
  src = bev.BevImages(scenes=_Fixed(s))
  im = src.vsa_images("x", 0, "s0", [2, 1], 10)
  assert len(im) == 1 and "labelled 1 to 2" in im.description
  rgb = codec.decode(im.data[0])
  assert rgb.shape == (512, 512, 3)
  assert _red(rgb)[:200].any() and _red(rgb)[312:].any()  # both agents in view (+x up)
  assert "m per pixel" in im.description and "not a photo" in im.description
  assert im.data == src.vsa_images("x", 0, "s0", [2, 1], 10).data  # deterministic bytes
  assert im.data != src.vsa_images("x", 0, "s0", [1, 2], 10).data  # the numbers follow order
  sc = src.sc_images("x", 0, "s0", 10)
  assert not _red(codec.decode(sc.data[0])).any() and "centred on your car" in sc.description


def test_codec_budget_mime_and_tokens():
  rng = np.random.default_rng(0)
  noise = rng.integers(0, 255, (600, 800, 3), np.uint8)
  png = codec.encode_within(noise, 0)
  assert codec.mime_type(png) == "image/png" and codec.size_of(png) == (800, 600)
  small = codec.encode_within(noise, 100_000, max_side=400)
  assert codec.mime_type(small) == "image/jpeg" and len(small) <= 100_000
  assert max(codec.size_of(small)) <= 400
  fitted = codec.fit_request((png, png, small), 250_000)
  assert sum(map(len, fitted)) <= 250_000 and fitted[2] == small  # small enough: kept as is
  assert codec.fit_request((png,), 0) == (png,)
  with pytest.raises(ValueError, match="neither PNG nor JPEG"):
    codec.mime_type(b"GIF89a....")
  assert tokens.image_tokens("gemini", 384, 384) == 258
  assert tokens.image_tokens("gemini", 512, 512) == 258
  assert tokens.image_tokens("gemini", 1600, 900) == 258 * 3 * 2
  assert tokens.image_tokens("openai", 512, 512) == 85 + 170
  assert tokens.image_tokens("openai", 2048, 4096) == 85 + 170 * 2 * 3  # 768x1536 after scaling
  assert tokens.image_tokens("qwen2_vl", 512, 512) == 18 * 18
  assert tokens.rule_for("auto", "gemini") == "gemini"
  assert tokens.rule_for("auto", "simulated") == "fixed"
  with pytest.raises(ValueError, match="image_token_rule"):
    tokens.rule_for("tiles", "gemini")


def test_image_kind_defaults():
  c = config.get_mllm_config()
  assert create.image_kind(c) == "none"  # the simulated backend reads no pixels
  c.backend = "openai"
  assert create.image_kind(c) == "bev"
  c.backend, c.replay_backend = "replay", "gemini"
  assert create.image_kind(c) == "bev"  # a replay asks for the same images, so the same keys
  c.images = "camera"
  with pytest.raises(ValueError, match="camera.log_dir"):
    create.create_image_source(c)
  c.camera.log_dir = "/no/such/rigs"
  with pytest.raises(NotADirectoryError, match="/no/such/rigs"):
    create.create_image_source(c)
  c.images = "photos"
  with pytest.raises(ValueError, match="mllm.images"):
    create.image_kind(c)


@pytest.mark.skipif(not os.path.exists(WOMD), reason="needs ../shared (the real WOMD record)")
def test_real_womd_record_requests_carry_numbered_renderings():
  c = config.get_mllm_config()
  c.backend, c.model = "openai", "any"
  arrays = read_shard_arrays(WOMD)
  src = create.create_image_source(c)
  planned = plan_requests(WOMD, arrays, c, src)
  kinds = [p.request.kind for p in planned]
  assert kinds.count("scene") == 1 and "cyclist" in kinds  # the record's cyclist target
  for p in planned:
    assert len(p.request.images) == 1 and "rendered top-down map" in p.request.prompt
    rgb = codec.decode(p.request.images[0])
    assert rgb.shape == (512, 512, 3)
    assert _red(rgb).any() == (p.request.kind != "scene")
    assert p.request.prompt_version == prompts.PROMPT_VERSION
  # The road is drawn: many pixels differ from the background.
  assert (codec.decode(planned[-1].request.images[0]) != bev.BACKGROUND).any(-1).mean() > 0.05


def test_render_tool_writes_what_a_request_carries(tmp_path):
  import json  # pylint: disable=g-import-not-at-top
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  from tests.mllm import shards  # pylint: disable=g-import-not-at-top
  paths = shards.write_dataset(tmp_path, num_shards=1, records_per_shard=2, seed=1)
  root = os.path.join(os.path.dirname(__file__), "..", "..")
  out = tmp_path / "render"
  cmd = [sys.executable, os.path.join(root, "tools", "render.py"), f"--input={paths[0]}",
         "--scenario_id=s0_1", f"--out={out}", "--mllm.bev.orientation=north_up"]
  proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False,
                        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
  assert proc.returncode == 0, proc.stderr[-2000:]
  index = json.loads((out / "s0_1" / "requests.json").read_text())
  c = config.get_mllm_config()
  c.images, c.bev.orientation = "bev", "north_up"
  arrays = read_shard_arrays(paths[0])
  planned = plan_requests(paths[0], arrays, c, create.create_image_source(c), records=[1])
  assert [r["kind"] for r in index["requests"]] == [p.request.kind for p in planned]
  for r, p in zip(index["requests"], planned):
    assert (out / "s0_1" / r["prompt"]).read_text() == p.request.prompt
    assert tuple((out / "s0_1" / f).read_bytes() for f in r["images"]) == p.request.images
  bad = subprocess.run(cmd[:3] + ["--scenario_id=nope", f"--out={out}"], capture_output=True,
                       text=True, timeout=300, check=False)
  assert bad.returncode == 1 and "nope" in bad.stderr


def test_camera_images_from_a_rig_folder_reach_the_planned_requests(tmp_path):
  """mllm.images=camera end to end: a rig.json folder per scenario, boxes from the records."""
  import json  # pylint: disable=g-import-not-at-top
  from PIL import Image  # pylint: disable=g-import-not-at-top
  from tests.mllm import shards  # pylint: disable=g-import-not-at-top
  paths = shards.write_dataset(tmp_path, num_shards=1, records_per_shard=1, seed=2)
  arrays = read_shard_arrays(paths[0])
  sdc_xy = arrays.xy[0, 0]
  # A camera on the SDC (heading 0 in these records) looking along +x, 1.5 m up.
  sensor_to_ego = np.eye(4)
  sensor_to_ego[:3, :3] = np.stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]], axis=1)
  sensor_to_ego[2, 3] = 1.5
  pose = np.eye(4)
  pose[:2, 3] = sdc_xy
  folder = tmp_path / "rigs" / arrays.scenario_ids[0]
  folder.mkdir(parents=True)
  frames = []
  for step in (0, 5, 10):
    name = f"front_{step}.png"
    Image.fromarray(np.full((480, 640, 3), 40 + 10 * step, np.uint8)).save(folder / name)
    frames.append({"step": step, "camera": "CAM_FRONT", "image": name,
                   "ego_to_global": pose.tolist()})
  (folder / "rig.json").write_text(json.dumps({"cameras": [{
      "name": "CAM_FRONT", "intrinsics": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
      "sensor_to_ego": sensor_to_ego.tolist(), "width": 640, "height": 480}],
      "frames": frames}))
  c = config.get_mllm_config()
  c.images, c.camera.log_dir = "camera", str(tmp_path / "rigs")
  c.num_context_agents = 20
  planned = plan_requests(paths[0], arrays, c, create.create_image_source(c))
  with_frames = [p.request for p in planned if p.request.kind != "scene" and p.request.images]
  assert with_frames, "no agent in front of the camera: change the seed"
  for req in with_frames:
    assert "camera frame (CAM_FRONT) with a red box" in req.prompt
    first = codec.decode(req.images[0])
    assert first.shape == (480, 640, 3) and _red(first).any()
    assert all(codec.decode(b).shape == (224, 224, 3) for b in req.images[1:])
  (scene_request,) = [p.request for p in planned if p.request.kind == "scene"]
  assert len(scene_request.images) == 1 and "current camera frame" in scene_request.prompt
