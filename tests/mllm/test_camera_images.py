"""Camera image source: projection, visibility tests, camera choice, images and descriptions.

The frames are drawn by the tests with known geometry: 640x480 pinhole cameras (f = 500 px)
1.5 m above the ego origin, and an ego that moves and turns between steps, so any mix-up of
frames (global / ego / camera, or the pose of another step) moves the boxes visibly.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from pnf_jax.mllm.images import camera as cam
from pnf_jax.mllm.images import camera_geometry as cam_geo
from pnf_jax.mllm.images import camera_rig as cam_rig
from pnf_jax.mllm.images import source as images_source
from pnf_jax.mllm.images import codec
from pnf_jax.mllm.images.scene import SceneArrays

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
CX, CY = WIDTH / 2, HEIGHT / 2
MOUNT_Z = 1.5
FRAME_STEPS = (0, 5, 10)  # 2 Hz keyframes, as nuScenes gives
CAR = (4.0, 2.0, 1.5)
AGENT_COLOUR = (250, 250, 0)


def background(step: int) -> tuple[int, int, int]:
  """A distinct, non-red colour per step."""
  return (10 * step, 100 + 10 * step, 200)


def ego_to_global(step: int) -> np.ndarray:
  """The ego turns 0.05 rad and advances 1 m per step; at step 10 it is at yaw 0.7."""
  yaw = 0.7 + 0.05 * (step - 10)
  pose = np.eye(4)
  pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
  pose[:3, 3] = [100.0 + (step - 10) * np.cos(0.7), -50.0 + (step - 10) * np.sin(0.7), 3.0]
  return pose


def make_camera(name: str = "CAM_FRONT", facing: float = 0.0) -> cam_rig.Camera:
  """A camera at (0, 0, MOUNT_Z) in the ego frame looking along ego yaw `facing`."""
  forward = np.array([np.cos(facing), np.sin(facing), 0.0])
  right = np.array([np.sin(facing), -np.cos(facing), 0.0])
  down = np.array([0.0, 0.0, -1.0])
  sensor_to_ego = np.eye(4)
  sensor_to_ego[:3, :3] = np.stack([right, down, forward], axis=1)  # columns: camera x, y, z
  sensor_to_ego[2, 3] = MOUNT_Z
  intrinsics = np.array([[FOCAL, 0, CX], [0, FOCAL, CY], [0, 0, 1]])
  return cam_rig.Camera(name, intrinsics, sensor_to_ego, WIDTH, HEIGHT)


def make_scene(centers_ego, sizes=None, valid_from=None) -> SceneArrays:
  """One record whose agents stay put in the ego frame (so they move in the global frame).

  Args:
    centers_ego: [A,3] box centres in the ego frame.
    sizes: [A,3] (default: cars).
    valid_from: [A] first valid step (default 0).
  """
  centers_ego = np.asarray(centers_ego, np.float64)
  num_agents, steps = len(centers_ego), 11
  sizes = np.broadcast_to(np.asarray(CAR if sizes is None else sizes, np.float64),
                          (num_agents, 3))
  xyz = np.zeros((1, num_agents, steps, 3), np.float32)
  yaw = np.zeros((1, num_agents, steps), np.float32)
  for step in range(steps):
    pose = ego_to_global(step)
    xyz[0, :, step] = centers_ego @ pose[:3, :3].T + pose[:3, 3]
    yaw[0, :, step] = np.arctan2(pose[1, 0], pose[0, 0])
  first = np.zeros(num_agents, int) if valid_from is None else np.asarray(valid_from)
  valid = (np.arange(steps)[None, :] >= first[:, None])[None]
  return SceneArrays(
      scenario_ids=["s0"], agent_type=np.ones((1, num_agents), np.int32),
      is_sdc=np.zeros((1, num_agents), bool), is_target=np.ones((1, num_agents), bool),
      xyz=xyz, size=np.repeat(sizes[None, :, None, :], steps, axis=2).astype(np.float32),
      yaw=yaw, valid=valid,
      road_xyz=np.zeros((1, 1, 3), np.float32), road_type=np.zeros((1, 1), np.int32),
      road_id=np.zeros((1, 1), np.int32), road_valid=np.zeros((1, 1), bool),
      light_xyz=np.zeros((1, steps, 1, 3), np.float32),
      light_state=np.zeros((1, steps, 1), np.int32), light_valid=np.zeros((1, steps, 1), bool))


def front_box_px(center_ego, size=CAR) -> tuple[int, int, int, int]:
  """x0, y0, x1, y1 of a yaw-0 box ahead of the front camera, by hand (near face projects)."""
  x, y, z = center_ego
  depth = x - size[0] / 2
  u, v = CX - FOCAL * y / depth, CY - FOCAL * (z - MOUNT_Z) / depth
  half_w, half_h = FOCAL * size[1] / 2 / depth, FOCAL * size[2] / 2 / depth
  return (round(u - half_w), round(v - half_h), round(u + half_w), round(v + half_h))


def make_rig(cameras, painted=()) -> cam_rig.CameraRig:
  """Frames at FRAME_STEPS, solid `background(step)`, with AGENT_COLOUR over `painted` boxes."""
  frames = {}
  for step in FRAME_STEPS:
    by_camera = {}
    for camera in cameras:
      rgb = np.empty((HEIGHT, WIDTH, 3), np.uint8)
      rgb[:] = background(step)
      for x0, y0, x1, y1 in painted if camera.name == "CAM_FRONT" else ():
        rgb[y0:y1, x0:x1] = AGENT_COLOUR
      by_camera[camera.name] = cam_rig.CameraFrame(rgb, ego_to_global(step))
    frames[step] = by_camera
  return cam_rig.CameraRig(tuple(cameras), frames)


class FixedScenes:
  def __init__(self, scene: SceneArrays):
    self.scene = scene

  def get(self, path: str) -> SceneArrays:
    del path
    return self.scene


class MemoryLog:
  def __init__(self, rig: cam_rig.CameraRig, scenario_id: str = "s0"):
    self._rig, self._scenario_id = rig, scenario_id

  def rig(self, shard, record, scenario_id):
    del shard, record
    return self._rig if scenario_id == self._scenario_id else None


def source(rig, scene, **kw) -> cam.CameraImages:
  return cam.CameraImages(MemoryLog(rig), scenes=FixedScenes(scene), **kw)


def views(scene: SceneArrays, camera: cam_rig.Camera, step: int = 10) -> cam_geo.AgentViews:
  return cam_geo.agent_views(camera, ego_to_global(step), scene.xyz[0, :, step],
                         scene.size[0, :, step], scene.yaw[0, :, step], scene.valid[0, :, step],
                         np.arange(scene.xyz.shape[1]))


def image_numbers(description: str) -> list[int]:
  """Every image number the description names ("Image 3", "images 3-5"), in order."""
  numbers = []
  for first, last in re.findall(r"[Ii]mages? (\d+)(?:-(\d+))?", description):
    numbers += list(range(int(first), int(last or first) + 1))
  return numbers


def is_red(rgb: np.ndarray) -> np.ndarray:
  return (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)


# ---------------------------------------------------------------------------- geometry

def test_box_ahead_projects_to_principal_point():
  scene = make_scene([[20.0, 0.0, MOUNT_Z]])
  corners = cam_geo.box_corners(scene.xyz[0, :, 10], scene.size[0, :, 10], scene.yaw[0, :, 10])
  assert corners.shape == (1, 8, 3)
  np.testing.assert_allclose(corners.mean(axis=1), scene.xyz[0, :, 10], atol=1e-4)
  front = make_camera()
  uv, depth = cam_geo.project_boxes(front, ego_to_global(10), corners)
  assert uv.shape == (1, 8, 2) and depth.shape == (1, 8)
  np.testing.assert_allclose(np.sort(np.unique(depth.round(3))), [18.0, 22.0], atol=1e-3)
  box = cam_geo.view_boxes(front, ego_to_global(10), corners).box[0]
  assert abs((box[0] + box[2]) / 2 - CX) < 1 and abs((box[1] + box[3]) / 2 - CY) < 1
  near = 20.0 - CAR[0] / 2  # the near face is the widest in the image
  assert abs((box[2] - box[0]) - FOCAL * CAR[1] / near) < 0.5
  assert abs((box[3] - box[1]) - FOCAL * CAR[2] / near) < 0.5
  point = cam_geo.box_corners(scene.xyz[0, :, 10], np.zeros((1, 3)), scene.yaw[0, :, 10])
  uv, depth = cam_geo.project_boxes(front, ego_to_global(10), point)
  np.testing.assert_allclose(uv[0, 0], [CX, CY], atol=1e-2)
  np.testing.assert_allclose(depth[0, 0], 20.0, atol=1e-3)


def test_behind_off_image_far_and_tiny_are_dropped():
  scene = make_scene(
      [[20.0, 0.0, MOUNT_Z], [-20.0, 0.0, MOUNT_Z], [10.0, 30.0, MOUNT_Z],
       [80.0, -20.0, MOUNT_Z], [15.0, 3.0, MOUNT_Z]],
      sizes=[CAR, CAR, CAR, (4.0, 6.0, 6.0), (0.2, 0.2, 0.2)])
  v = views(scene, make_camera())
  assert v.seen.tolist() == [True, False, False, False, False]
  assert v.visible_fraction[1] == 0  # behind the camera
  assert v.visible_fraction[2] < 0.5  # off the image
  assert v.distance[3] > 50 and v.visible_fraction[3] == 1  # only too far
  assert np.all(v.box[3, 2:] - v.box[3, :2] >= 24)
  assert np.min(v.box[4, 2:] - v.box[4, :2]) < 24 and v.visible_fraction[4] == 1  # too small
  images = source(make_rig([make_camera()]), scene).vsa_images("shard", 0, "s0", [1, 2, 3, 4], 10)
  assert images == images_source.Images()
  images = source(make_rig([make_camera()]), scene).vsa_images("shard", 0, "s0", [3, 0], 10)
  assert images.description.endswith("Agent 1 is not seen by any camera.")


def test_nearer_box_occludes_farther_until_moved_aside():
  blocked = views(make_scene([[15.0, 0.0, MOUNT_Z], [30.0, 0.0, MOUNT_Z]]), make_camera())
  assert blocked.seen.tolist() == [True, False]
  assert blocked.occluded_fraction[1] > 0.9 and blocked.occluded_fraction[0] == 0
  assert np.min(blocked.box[1, 2:] - blocked.box[1, :2]) >= 24  # dropped only for occlusion
  aside = views(make_scene([[15.0, -4.0, MOUNT_Z], [30.0, 0.0, MOUNT_Z]]), make_camera())
  assert aside.seen.tolist() == [True, True] and aside.occluded_fraction[1] == 0


def test_choose_cameras_prefers_larger_box_then_camera_order():
  seen = np.array([[True, True, False, True], [True, False, False, True]])
  area = np.array([[10.0, 5.0, 99.0, 7.0], [20.0, 50.0, 99.0, 7.0]])
  assert cam_geo.choose_cameras(seen, area).tolist() == [1, 0, -1, 0]


# ------------------------------------------------------------------------------ images

AHEAD, RIGHT, LEFT_LATE, BEHIND = ([20.0, 0.0, MOUNT_Z], [20.0, -6.0, MOUNT_Z],
                                   [25.0, 5.0, MOUNT_Z], [-20.0, 0.0, MOUNT_Z])


def vsa_case(**kw):
  """Agents: 0 ahead (painted), 1 right (never requested), 2 left from step 3, 3 behind."""
  scene = make_scene([AHEAD, RIGHT, LEFT_LATE, BEHIND], valid_from=[0, 0, 3, 0])
  rig = make_rig([make_camera()], painted=[front_box_px(AHEAD)])
  return source(rig, scene, **kw).vsa_images("shard", 0, "s0", [0, 2, 3], 10)


def test_vsa_frames_crops_and_description_agree():
  images = vsa_case()
  assert images.description == (
      "Image 1 is a camera frame (CAM_FRONT) with a red box numbered by the list around "
      "agents 1 and 2. Images 2-4 are crops of agent 1 (now, 0.5 s and 1.0 s ago); images "
      "5-6 are crops of agent 2 (now, 0.5 s ago). Agent 3 is not seen by any camera.")
  assert image_numbers(images.description) == list(range(1, len(images) + 1))
  frame = codec.decode(images.data[0])
  assert frame.shape == (HEIGHT, WIDTH, 3)
  x0, y0, x1, y1 = front_box_px(AHEAD)
  mid = (y0 + y1) // 2
  assert is_red(frame[mid, x0 - 3:x0]).all() and is_red(frame[mid, x1:x1 + 3]).all()
  assert is_red(frame[y1:y1 + 3, (x0 + x1) // 2]).all()
  assert not is_red(frame[y0 + 4:y1 - 4, x0 + 4:x1 - 4]).any()  # the agent stays visible
  rx0, ry0, rx1, ry1 = front_box_px(RIGHT)
  assert not is_red(frame[ry0 - 10:ry1 + 10, rx0 - 10:rx1 + 10]).any()  # not requested
  assert is_red(frame[:, : WIDTH // 2 - 40]).any()  # agent 2, on the left, is boxed
  crops = [codec.decode(d) for d in images.data[1:]]
  assert all(c.shape == (224, 224, 3) for c in crops)
  # Agent 1's crops: its own step's background around the painted box in the centre; a box
  # placed with the wrong step's pose or position would miss the painted pixels.
  for crop, step in zip(crops[:3], (10, 5, 0)):
    assert np.abs(crop[2, 2].astype(int) - background(step)).max() <= 2
    assert np.abs(crop[112, 112].astype(int) - AGENT_COLOUR).max() <= 2


def test_past_crops_follow_stride_and_count():
  images = vsa_case(num_past_crops=1, crop_size=64)
  assert "Images 2-3 are crops of agent 1 (now, 0.5 s ago); images 4-5" in images.description
  assert len(images) == 5 and codec.decode(images.data[1]).shape == (64, 64, 3)
  images = vsa_case(num_past_crops=0)
  assert "Image 2 is a crop of agent 1 (now); image 3 is a crop of agent 2" in images.description
  assert len(images) == 3


def test_agent_on_the_left_uses_the_left_camera():
  front, left = make_camera(), make_camera("CAM_FRONT_LEFT", np.pi / 2)
  scene = make_scene([[0.0, 15.0, MOUNT_Z], AHEAD])
  rig = make_rig([front, left])
  images = source(rig, scene).vsa_images("shard", 0, "s0", [0, 1], 10)
  assert images.description.startswith(
      "Images 1-2 are camera frames (CAM_FRONT, CAM_FRONT_LEFT) with a red box numbered by "
      "the list around each agent: agent 2 in CAM_FRONT, agent 1 in CAM_FRONT_LEFT. ")
  assert image_numbers(images.description) == list(range(1, len(images) + 1))
  left_frame = codec.decode(images.data[1])
  assert is_red(left_frame[int(CY), : int(CX)]).any()  # the box ahead of the left camera
  single = source(rig, scene).vsa_images("shard", 0, "s0", [0], 10)
  assert single.description.startswith("Image 1 is a camera frame (CAM_FRONT_LEFT)")
  assert len(single) == 4 and np.array_equal(codec.decode(single.data[0]), left_frame)


def test_sc_images_latest_frames_of_listed_cameras():
  front = make_camera()
  rig = make_rig([front, make_camera("CAM_FRONT_LEFT", np.pi / 2)])
  src = source(rig, make_scene([AHEAD]), sc_cameras=("CAM_FRONT_LEFT", "CAM_BACK", "CAM_FRONT"))
  images = src.sc_images("shard", 0, "s0", 10)
  assert images.description == (
      "Images 1-2 are the current camera frames: CAM_FRONT_LEFT, CAM_FRONT.")
  assert np.array_equal(codec.decode(images.data[1]), rig.frames[10]["CAM_FRONT"].image)
  older = src.sc_images("shard", 0, "s0", 8)
  assert older.description == ("Images 1-2 are the latest camera frames: CAM_FRONT_LEFT from "
                               "0.3 s ago, CAM_FRONT from 0.3 s ago.")
  assert np.array_equal(codec.decode(older.data[1]), rig.frames[5]["CAM_FRONT"].image)
  assert src.sc_images("shard", 0, "other", 10) == images_source.Images()


def test_output_is_deterministic():
  assert vsa_case() == vsa_case()
  assert vsa_case(max_side=320).data[0] != vsa_case().data[0]


# --------------------------------------------------------------------------- directory

def write_rig(folder, rig: cam_rig.CameraRig, **overrides) -> None:
  folder.mkdir(parents=True)
  doc = {"cameras": [{"name": c.name, "intrinsics": c.intrinsics.tolist(),
                      "sensor_to_ego": c.sensor_to_ego.tolist(), "width": c.width,
                      "height": c.height} for c in rig.cameras],
         "frames": []}
  for step, by_camera in sorted(rig.frames.items()):
    for name, frame in by_camera.items():
      image = f"img/{name}_{step}.png"
      (folder / "img").mkdir(exist_ok=True)
      (folder / image).write_bytes(codec.encode_png(frame.image))
      doc["frames"].append({"step": step, "camera": name, "image": image,
                            "ego_to_global": frame.ego_to_global.tolist()})
  doc.update(overrides)
  (folder / cam_rig.RIG_FILE).write_text(json.dumps(doc))


def test_directory_log_round_trip_reads_images_lazily(tmp_path):
  rig = make_rig([make_camera()], painted=[front_box_px(AHEAD)])
  write_rig(tmp_path / "s0", rig)
  log = cam_rig.DirectoryCameraLog(tmp_path)
  assert log.rig("shard", 0, "missing") is None
  read = log.rig("shard", 0, "s0")
  assert [c.name for c in read.cameras] == ["CAM_FRONT"] and sorted(read.frames) == [0, 5, 10]
  np.testing.assert_array_equal(read.cameras[0].intrinsics, rig.cameras[0].intrinsics)
  np.testing.assert_array_equal(read.frames[5]["CAM_FRONT"].ego_to_global, ego_to_global(5))
  (tmp_path / "s0" / "img" / "CAM_FRONT_0.png").unlink()  # never needed below
  scene = make_scene([AHEAD])
  from_dir = cam.CameraImages(log, scenes=FixedScenes(scene), num_past_crops=1)
  from_memory = source(rig, scene, num_past_crops=1)
  assert from_dir.vsa_images("shard", 0, "s0", [0], 10) == from_memory.vsa_images(
      "shard", 0, "s0", [0], 10)
  assert from_dir.sc_images("shard", 0, "s0", 10) == from_memory.sc_images("shard", 0, "s0", 10)


@pytest.mark.parametrize("change, message", [
    ({"cameras": [{"name": "CAM_FRONT", "intrinsics": [[1, 0, 0], [0, 1, 0]],
                   "sensor_to_ego": np.eye(4).tolist(), "width": 640, "height": 480}]},
     r"rig\.json: cameras\[0\]\.intrinsics must be a 3x3 matrix"),
    ({"frames": [{"step": 10, "camera": "CAM_FRONT", "image": "img/CAM_FRONT_10.png"}]},
     r"rig\.json: frames\[0\]\.ego_to_global is missing"),
    ({"frames": [{"step": 10, "camera": "CAM_BACK", "image": "img/CAM_FRONT_10.png",
                  "ego_to_global": np.eye(4).tolist()}]},
     r"rig\.json: frames\[0\]\.camera 'CAM_BACK' is not one of the cameras"),
    ({"frames": [{"step": 10, "camera": "CAM_FRONT", "image": "img/none.png",
                  "ego_to_global": np.eye(4).tolist()}]},
     r"rig\.json: frames\[0\]\.image 'img/none\.png' does not exist"),
])
def test_malformed_rig_names_file_and_field(tmp_path, change, message):
  write_rig(tmp_path / "s0", make_rig([make_camera()]), **change)
  with pytest.raises(ValueError, match=message):
    cam_rig.DirectoryCameraLog(tmp_path).rig("shard", 0, "s0")


def test_image_size_must_match_calibration():
  rig = make_rig([make_camera()])
  rig.frames[10]["CAM_FRONT"] = cam_rig.CameraFrame(np.zeros((240, 320, 3), np.uint8),
                                                ego_to_global(10))
  with pytest.raises(ValueError, match="320x240, the calibration 640x480"):
    source(rig, make_scene([AHEAD])).sc_images("shard", 0, "s0", 10)
