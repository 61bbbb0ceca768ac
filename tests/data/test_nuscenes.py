"""nuScenes end to end on a tiny tree the real devkit loads (tests/data/nuscenes_tree.py):
conversion, the batches it gives, map elements, camera boxes, errors, training, and the
challenge JSON scored by the devkit's own compute_metrics."""

import glob
import json
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

if os.environ.get("CI"):
  import nuscenes  # noqa: F401  CI installs the devkit (README's test command): missing fails
else:
  pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (README's test command)")

from configs import nuscenes_wayformer  # noqa: E402
from pnf_jax.data import pipeline, womd_spec  # noqa: E402
from pnf_jax.data.nuscenes import convert, prepare, roadgraph, tree as tree_lib  # noqa: E402
from pnf_jax.data import sidecar  # noqa: E402
from pnf_jax.data.synthetic import hidden  # noqa: E402
from pnf_jax.mllm import annotate, vocab  # noqa: E402
from pnf_jax.mllm import config as mllm_config  # noqa: E402
from pnf_jax.mllm.images import camera_geometry, camera_rig, codec  # noqa: E402
from pnf_jax.train import nuscenes_scoring, train  # noqa: E402
from tests.mllm import fake_llm_server as fake  # noqa: E402
from tests.data import nuscenes_tree  # noqa: E402

REPO = os.path.join(os.path.dirname(__file__), "..", "..")


def _config(root, converted):
  config = nuscenes_wayformer.get_config("tiny,baseline")
  config.data.nuscenes_root = str(root)
  config.data.nuscenes_version = "v1.0-mini"
  config.data.nuscenes_converted_dir = str(converted)
  config.data.nuscenes_num_shards = 2
  return config


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
  base = tmp_path_factory.mktemp("nuscenes")
  facts = nuscenes_tree.write_tree(base / "tree")
  config = _config(base / "tree", base / "converted")
  files = prepare.prepare(config.data, progress=False)
  return facts, config, files


def _index(files, key):
  return convert.SplitIndex.of_shards(files[key].split(","))


def _to_frame(xy, origin, heading):
  d = np.asarray(xy, np.float64) - origin
  c, s = math.cos(heading), math.sin(heading)
  return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def test_batches_hold_the_annotated_history_and_future(converted):
  """Every challenge instance is one target whose 2 s history and 6 s future, in its own
  frame, are the annotations the tree holds (to 1 cm), and no other target appears."""
  facts, config, files = converted
  layout = pipeline.layout_from_config(config.data)
  assert (layout.num_history, layout.num_future) == (5, 12)
  index = _index(files, "eval_files")
  seen = []
  for batch in pipeline.iterate_batches(files["eval_files"], config.data, layout,
                                        training=False, seed=0):
    batch.validate(layout)
    ids = batch.scenario_ids()
    for b, t in zip(*np.nonzero(batch.targets.valid & batch.scenario_valid[:, None])):
      object_id = int(batch.tracks.object_id[b, batch.targets.slot[b, t]])
      token = index.token(object_id, ids[b])
      instance, sample = token.split("_")
      seen.append(token)
      scene = next(s for s, samples in facts.sample_tokens.items() if sample in samples)
      order = facts.sample_tokens[scene]
      k = order.index(sample)
      origin = facts.positions[(instance, sample)][:2]
      heading = facts.yaw[(instance, sample)]
      np.testing.assert_allclose(batch.targets.frame_origin[b, t], origin, atol=1e-3)
      past = np.stack([facts.positions[(instance, order[k + d])][:2] for d in range(-4, 1)])
      future = np.stack([facts.positions[(instance, order[k + d])][:2] for d in range(1, 13)])
      np.testing.assert_allclose(batch.agents.xy[b, t, 0], _to_frame(past, origin, heading),
                                 atol=0.01)
      assert batch.agents.valid[b, t, 0].all() and batch.targets.future_valid[b, t].all()
      np.testing.assert_allclose(batch.targets.future_xy[b, t],
                                 _to_frame(future, origin, heading), atol=0.01)
      np.testing.assert_allclose(index.ground_truth[token], future, atol=1e-9)
      kind = batch.targets.type[b, t]
      category = facts.instance_category[instance]
      assert kind == {"vehicle.car": 1, "human.pedestrian.adult": 2, "vehicle.bicycle": 3}[category]
  assert sorted(seen) == sorted(facts.splits["mini_val"])


def test_the_ground_truth_scores_zero_through_the_frames(converted):
  """The targets' own futures, as mode 0, score ~0 against the devkit's float64 ground truth:
  the target frame -> global transform and the token mapping are right."""
  _, config, files = converted
  layout = pipeline.layout_from_config(config.data)
  scorer = nuscenes_scoring.ChallengeScorer(files["eval_files"])
  for batch in pipeline.iterate_batches(files["eval_files"], config.data, layout,
                                        training=False, seed=0):
    far = batch.targets.future_xy[:, :, None] + np.array([0.0, 50.0], np.float32)
    modes = np.concatenate([batch.targets.future_xy[:, :, None], far], axis=2)
    scorer.add(batch, modes, np.broadcast_to([0.9, 0.1], modes.shape[:3]))
  metrics = scorer.metrics()
  assert metrics["num_predictions"] == metrics["num_split_instances"] > 0
  assert metrics["MinADEK_1"] < 1e-3 and metrics["MissRateTopK_2_1"] == 0


def test_every_record_of_a_sample_has_the_same_slots(converted):
  """The tiny config's records hold 2 instances: a sample's 4-5 are split over several
  records, which mark their own share and list the same agents in the same slots."""
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  _, config, files = converted
  spec = womd_spec.parsing_spec(config.data.num_roadgraph_samples, womd_spec.NUSCENES_TIMING)
  by_sample = {}
  for shard in files["train_files"].split(","):
    for raw in tf.data.TFRecordDataset(shard):
      r = tf.io.parse_single_example(raw, spec)
      by_sample.setdefault(r["scenario/id"].numpy(), []).append(
          (r["state/id"].numpy(), r["state/tracks_to_predict"].numpy()))
  split = [records for records in by_sample.values() if len(records) > 1]
  assert split
  for records in split:
    ids = [i for i, _ in records]
    assert all((i == ids[0]).all() for i in ids)
    marked = np.stack([t for _, t in records])
    assert (marked.sum(axis=0) <= 1).all() and (marked.sum(axis=1) >= 1).all()


def test_map_elements_lie_where_the_tree_placed_them(converted):
  """Lane samples lie on the placed centrelines; crosswalk and stop-line samples on their
  polygons' outlines, which they cover to the sampling step."""
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  facts, config, files = converted
  shard = files["train_files"].split(",")[0]
  spec = womd_spec.parsing_spec(config.data.num_roadgraph_samples, womd_spec.NUSCENES_TIMING)
  record = next(iter(tf.data.TFRecordDataset(shard).map(
      lambda r: tf.io.parse_single_example(r, spec))))
  valid = record["roadgraph_samples/valid"].numpy()[:, 0] > 0
  xy = record["roadgraph_samples/xyz"].numpy()[valid, :2].astype(np.float64)
  kind = record["roadgraph_samples/type"].numpy()[valid, 0]

  def distance_to_outline(points, vertices):
    ring = np.concatenate([vertices, vertices[:1]])
    a, b = ring[:-1], ring[1:]
    ab = b - a
    t = np.clip(np.einsum("psk,sk->ps", points[:, None] - a, ab) / (ab ** 2).sum(-1), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)

  lanes = [np.asarray(v) for v in facts.lanes.values()]
  lane_points = xy[kind == roadgraph.LANE]
  assert len(lane_points) > 100
  on_a_lane = np.min([distance_to_outline(lane_points, line)  # a 2-point "ring" is its segment
                      for line in lanes + [np.asarray(v) for v in facts.lane_connectors.values()]],
                     axis=0)
  assert np.quantile(on_a_lane, 0.95) < 1e-3  # the connector is an arc: a few points off chords
  for layer, polygons in ((roadgraph.CROSSWALK, facts.ped_crossings),
                          (roadgraph.STOP_LINE, facts.stop_lines)):
    points = xy[kind == layer]
    (vertices,) = [np.asarray(v) for v in polygons.values()]
    assert len(points) and distance_to_outline(points, vertices).max() < 1e-3
    gaps = np.linalg.norm(vertices[:, None] - points[None], axis=-1).min(axis=1)
    assert gaps.max() <= 0.5 + 1e-6


def test_camera_boxes_land_where_the_devkit_projects_them(converted):
  """The converted rig projects the lead car's annotated box onto the pixels of the devkit's
  own box in that camera (`get_sample_data` + `view_points`)."""
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  from nuscenes.utils.geometry_utils import view_points  # pylint: disable=g-import-not-at-top
  facts, _, files = converted
  index = _index(files, "train_files")
  tokens = list(index.ground_truth)
  leads = [i for i, role in facts.instance_role.items() if role == "lead_car"]
  token = next(t for t in tokens if t.split("_")[0] in leads)
  lead = token.split("_")[0]
  sample = token.split("_")[1]
  converted_dir = os.path.dirname(files["train_files"].split(",")[0])
  rig = camera_rig.read_rig(os.path.join(converted_dir, "cameras", sample, camera_rig.RIG_FILE))
  camera = next(c for c in rig.cameras if c.name == "CAM_FRONT")
  frame = rig.frames[womd_spec.NUSCENES_TIMING.current_index]["CAM_FRONT"]
  assert frame.image.shape == (facts.image_size[1], facts.image_size[0], 3)
  w, l, h = facts.box_size[lead]
  corners = camera_geometry.box_corners(facts.positions[(lead, sample)][None],
                                        np.array([[l, w, h]]), np.array([facts.yaw[(lead, sample)]]))
  uv, _ = camera_geometry.project_boxes(camera, frame.ego_to_global, corners)
  nusc = NuScenes("v1.0-mini", dataroot=facts.root, verbose=False)
  _, boxes, intrinsic = nusc.get_sample_data(facts.sample_data_tokens[(sample, "CAM_FRONT")])
  (box,) = [b for b in boxes if b.token == facts.annotation_tokens[(lead, sample)]]
  theirs = view_points(box.corners(), np.asarray(intrinsic), normalize=True)[:2].T
  # The same 8 corners (the two corner orders differ): each one's match within 1e-6 px.
  gaps = np.linalg.norm(uv[0][:, None] - theirs[None], axis=-1)
  assert gaps.min(axis=1).max() < 1e-6 and gaps.min(axis=0).max() < 1e-6
  assert len(set(gaps.argmin(axis=1))) == 8
  assert ((theirs >= 0) & (theirs < facts.image_size)).all()


def test_a_converted_split_is_reused_until_the_tree_changes(converted):
  facts, config, files = converted
  shards = files["train_files"].split(",")
  before = [os.stat(f).st_mtime_ns for f in shards]
  assert prepare.prepare(config.data, progress=False) == files
  assert [os.stat(f).st_mtime_ns for f in shards] == before
  sample_table = os.path.join(facts.root, facts.version, "sample.json")
  os.utime(sample_table, ns=(1, 1))
  assert prepare.prepare(config.data, progress=False) == files
  assert [os.stat(f).st_mtime_ns for f in shards] != before


def test_a_broken_tree_names_the_file_and_token(tmp_path):
  facts = nuscenes_tree.write_tree(tmp_path / "tree")
  config = _config(tmp_path / "tree", tmp_path / "converted")
  nuscenes_tree.add_split_token(facts, "mini_train", "0" * 32 + "_" + "1" * 32)
  with pytest.raises(tree_lib.TreeError, match=r"prediction_scenes\.json: split 'mini_train' "
                     r"names '0{32}_1{32}'"):
    prepare.prepare(config.data, progress=False)
  path = nuscenes_tree.remove_map(facts)
  with pytest.raises(tree_lib.TreeError, match=f"{path}: missing"):
    prepare.prepare(config.data, progress=False)
  path = nuscenes_tree.remove_table(facts, "sample_annotation")
  with pytest.raises(tree_lib.TreeError, match=f"{path}: missing"):
    prepare.prepare(config.data, progress=False)


def _sent_openai(body):
  content = body["messages"][0]["content"]
  return content[-1]["text"], [fake.data_url_image(p) for p in content[:-1]]


@pytest.fixture(scope="module")
def sidecars(converted, tmp_path_factory):
  """Both splits annotated through the openai SDK (a fake server) with camera images; the
  requests as the server received them."""
  _, config, files = converted
  out = str(tmp_path_factory.mktemp("sidecars"))
  c = mllm_config.get_mllm_config()
  c.progress, c.backend, c.model, c.images = False, "openai", "m", "camera"
  c.camera.log_dir = os.path.join(config.data.nuscenes_converted_dir, "cameras")

  def respond(path, body):
    prompt, _ = _sent_openai(body)
    return fake.openai_ok(fake.table_answer(prompt, "<RAINY> <DAY> <RESIDENTIAL> <YES>"))

  with pytest.MonkeyPatch.context() as env, fake.FakeLLMServer(responder=respond) as server:
    env.setenv("OPENAI_API_KEY", "k")
    c.base_url = server.url + "/v1"
    shards = files["train_files"].split(",") + files["eval_files"].split(",")
    report = annotate.annotate(shards, out, c)
    received = [_sent_openai(q["body"]) for q in server.requests]
  assert report.finished and report.defects == {}, report.table()
  return out, shards, received


def test_annotation_sends_camera_frames_with_boxes_and_crops(sidecars):
  """The VSA sees the sample's camera frame with red numbered boxes and crops 0.5 s and 1 s
  back (2 Hz keyframes); the SC sees the front camera; every shard gets its sidecar."""
  out, shards, received = sidecars
  vsa = [(p, im) for p, im in received if "Final answer" not in p]
  sc = [(p, im) for p, im in received if "Final answer" in p]
  assert vsa and sc
  framed = [(p, im) for p, im in vsa if im]
  assert framed, "no VSA request carried an image"
  for prompt, images in framed:
    assert "red box" in prompt and images[0][0] == "image/png"
    assert (codec.decode(images[0][1]) == (255, 0, 0)).all(-1).sum() > 20
  assert any("0.5 s and 1.0 s ago" in p for p, _ in framed)
  assert all(len(im) == 1 and "CAM_FRONT" in p for p, im in sc)
  for shard in shards:
    ids, agent, scene = sidecar.read_shard(sidecar.sidecar_path(shard, out),
                                           *vocab.MULTIHOT_DIMS)
    assert len(ids) and scene[:, vocab.scene_column("weather", "RAINY")].all()


def test_the_labels_are_the_simulated_mllm_present_answers(converted, tmp_path):
  """The converter's hidden files hold the annotators' labels at each record's sample in the
  vocabulary's words; the simulated backend (noise off) answers from them."""
  facts, _, files = converted
  shards = files["eval_files"].split(",")
  for shard in shards:
    for record in hidden.read_hidden(shard):
      for answers in record["agents"].values():
        questions = vocab.question_set(answers["class"])
        for name, answer in answers.items():
          assert name == "class" or answer in questions.question(name).choices
  c = mllm_config.get_mllm_config()
  c.progress, c.backend = False, "simulated"
  c.simulated.update(accuracy=1.0, unsure_rate=0.0, hallucination_rate=0.0,
                     format_defect_rate=0.0)
  report = annotate.annotate(shards, str(tmp_path), c)
  assert report.finished and report.defects == {}, report.table()
  parked = vocab.agent_column("vehicle", "parked", "YES")
  day = vocab.scene_column("time_of_day", "DAY")
  parked_seen = 0
  for shard in shards:
    ids, agent, scene = sidecar.read_shard(sidecar.sidecar_path(shard, str(tmp_path)),
                                           *vocab.MULTIHOT_DIMS)
    assert scene[:, day].all()
    for r, record in enumerate(hidden.read_hidden(shard)):
      for slot, answers in record["agents"].items():
        if agent[r, int(slot), vocab.agent_flag_column(answers["class"])]:  # asked
          assert agent[r, int(slot), parked] == (answers.get("parked") == "YES")
          parked_seen += answers.get("parked") == "YES"
  assert parked_seen  # the parked car is asked about, and answered parked
  c.simulated.knowledge = "future_oracle"  # the labels know no future: refused, not UNSURE
  with pytest.raises(ValueError, match="has no 'agents_future_oracle' answers"):
    annotate.annotate(shards, str(tmp_path / "oracle"), c)


def test_train_evaluate_and_the_devkit_scores_our_json(converted, tmp_path):
  """`python -m pnf_jax.main` (+PnF with no sidecar folder: it makes the simulated answers
  from the labels) on the tree: trains on mini_train, evaluates on mini_val, writes the table
  (labelled simulated) and the challenge JSON; the devkit's compute_metrics of that JSON
  equals ours."""
  from nuscenes.eval.prediction import metrics as devkit_metrics  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.prediction.compute_metrics import compute_metrics  # pylint: disable=g-import-not-at-top
  from nuscenes.eval.prediction.config import PredictionConfig  # pylint: disable=g-import-not-at-top
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  from nuscenes.prediction import PredictHelper  # pylint: disable=g-import-not-at-top
  facts, config, _ = converted
  workdir = tmp_path / "run"
  env = {**os.environ, "PNF_JAX_CACHE": str(tmp_path / "cache"), "JAX_PLATFORMS": "cpu"}
  done = subprocess.run(
      [sys.executable, "-m", "pnf_jax.main", "--config=configs/nuscenes_wayformer.py:tiny",
       f"--workdir={workdir}", f"--config.data.nuscenes_root={facts.root}",
       "--config.data.nuscenes_version=v1.0-mini",
       f"--config.data.nuscenes_converted_dir={config.data.nuscenes_converted_dir}"],
      capture_output=True, text=True, timeout=600, cwd=REPO, env=env, check=False)
  assert done.returncode == 0, done.stderr[-3000:]
  assert "PnF reads SIMULATED MLLM answers from the nuScenes annotators' labels" in done.stdout
  # It trained on packed rows preprocessed beside the converted shards: every instance once.
  manifests = [json.loads(pathlib.Path(p).read_text()) for p in glob.glob(os.path.join(
      config.data.nuscenes_converted_dir, "preprocessed", "*", "*.tfrecord.json"))]
  assert manifests and sum(m["packed"]["targets"] for m in manifests) == len(
      facts.splits["mini_train"])
  made = json.loads((workdir / "config.json").read_text())["data"]["sidecar_dir"]
  assert made and os.path.isdir(made)
  step = config.train.num_steps
  # --mode=predict, in this process (one compile, no second start): the latest checkpoint is
  # the final state, so its challenge JSON is the last evaluation's (to the rounding of this
  # process's 8 devices, where the run had one).
  predict_config = nuscenes_wayformer.get_config("tiny")
  predict_config.data.update(nuscenes_root=facts.root, nuscenes_version="v1.0-mini",
                             nuscenes_converted_dir=config.data.nuscenes_converted_dir,
                             sidecar_dir=made)
  predict_config.eval.checkpoint = "latest"
  prepare.point_config_at_converted(predict_config, progress=False)
  train.predict(predict_config, str(workdir))
  predicted = json.loads((workdir / "eval" / f"nuscenes_predict_{step}.json").read_text())
  evaluated = json.loads((workdir / "eval" / f"nuscenes_eval_{step}.json").read_text())
  assert [(p["instance"], p["sample"]) for p in predicted] == [
      (p["instance"], p["sample"]) for p in evaluated]
  np.testing.assert_allclose([p["prediction"] for p in predicted],
                             [p["prediction"] for p in evaluated], atol=1e-3)
  ours = json.loads((workdir / "eval" / f"metrics_eval_{step}.json").read_text())
  ours = ours.get("metrics", ours)
  table = (workdir / "eval" / f"nuscenes_eval_{step}.md").read_text()
  assert "| minADE_1 | minADE_5 | minFDE_1 | minFDE_5 | MissRate@2m_5 |" in table
  assert "SIMULATED" in table.splitlines()[0], table.splitlines()[0]
  predictions = json.loads((workdir / "eval" / f"nuscenes_eval_{step}.json").read_text())
  assert len(predictions) == len(facts.splits["mini_val"]) == ours["num_predictions"]
  helper = PredictHelper(NuScenes("v1.0-mini", dataroot=facts.root, verbose=False))
  ks = [1, 5, 10]
  devkit_config = PredictionConfig(
      [devkit_metrics.MinADEK(ks, [devkit_metrics.RowMean()]),
       devkit_metrics.MinFDEK(ks, [devkit_metrics.RowMean()]),
       devkit_metrics.MissRateTopK(ks, [devkit_metrics.RowMean()], tolerance=2.0)], seconds=6)
  theirs = compute_metrics(predictions, helper, devkit_config)
  for prefix, ours_name in (("MinADEK", "MinADEK"), ("MinFDEK", "MinFDEK"),
                            ("MissRateTopK", "MissRateTopK_2")):
    (devkit_name,) = [n for n in theirs if n.startswith(prefix)]
    for k, value in zip(ks, theirs[devkit_name]["RowMean"]):
      assert abs(value - ours[f"{ours_name}_{k}"]) < 1e-6, (devkit_name, k)
