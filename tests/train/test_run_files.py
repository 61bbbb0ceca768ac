"""A run's files go through tf.io.gfile: TF's in-memory filesystem (ram://) stands in for gs://.

A write that bypassed gfile (os.makedirs, open) would make a local folder named "ram:" instead,
which every test here checks is absent.
"""

import json
import os

import numpy as np
import pytest

from pnf_jax.data import womd_spec
from pnf_jax.data.batch import BatchLayout, random_batch
from pnf_jax.metrics import womd
from pnf_jax.train import logs, pictures, predict, run_files
from tests.eval.test_reports import run as accumulator_of


@pytest.fixture
def remote(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)  # where a bypassing write would land
  yield f"ram://{tmp_path.name}"
  assert not os.path.exists(tmp_path / "ram:")


def test_writes_reads_appends_and_lists_on_another_filesystem(remote):
  path = run_files.write(f"{remote}/a/b.txt", "one")
  assert run_files.read(path) == "one" and run_files.listdir(f"{remote}/a") == ["b.txt"]
  run_files.append_line(f"{remote}/a/log.jsonl", "1")
  run_files.append_line(f"{remote}/a/log.jsonl", "2")
  assert run_files.read(f"{remote}/a/log.jsonl") == "1\n2\n"
  run_files.save_npz(f"{remote}/x.npz", lambda f: np.savez_compressed(f, v=np.arange(4)))
  np.testing.assert_array_equal(run_files.load_npz(f"{remote}/x.npz")["v"], np.arange(4))
  assert run_files.listdir(f"{remote}/none") == [] and not run_files.isdir(f"{remote}/none")
  assert run_files.absolute("gs://bucket/run") == "gs://bucket/run"
  assert run_files.absolute("run") == os.path.abspath("run")


def test_metrics_records_predictions_and_pictures_land_in_a_remote_workdir(remote):
  logs.write_metrics_json(remote, "eval", 3, {"minADE": 1.5})
  logs.write_metrics_json(remote, "eval", 6, {"minADE": float("nan")})
  lines = run_files.read(f"{remote}/eval/metrics.jsonl").splitlines()
  assert [json.loads(l)["step"] for l in lines] == [3, 6]
  assert json.loads(run_files.read(f"{remote}/eval/metrics_eval_6.json"))["metrics"] == {
      "minADE": None}

  layout = BatchLayout(num_targets=2, num_agents=4, num_polylines=2, points_per_polyline=2)
  batch = random_batch(layout, 2, seed=3)
  batch.scenario_id[:] = 0
  batch.scenario_id[0, :2] = list(b"s0")
  batch.scenario_id[1, :2] = list(b"s1")
  traj = np.zeros((2, 2, 6, 80, 2), np.float32)
  scores = np.full((2, 2, 6), 1 / 6, np.float32)
  path = f"{remote}/predictions/p.npz"
  with predict.PredictionWriter(path, metadata={"checkpoint_step": 6}) as writer:
    writer.add(batch, traj, scores)
  assert predict.read_predictions(path).metadata["checkpoint_step"] == 6

  acc = accumulator_of([0.5, 1.0])
  records = logs.records_path(remote, "eval", 6)
  run_files.save_npz(records, acc.save)
  back = run_files.load_npz(records, womd.MotionMetricsAccumulator.load)
  assert back.scenario_ids == acc.scenario_ids and back.result() == acc.result()

  drawn = pictures.EvalPictures(1, womd_spec.WOMD_TIMING)
  drawn.add(batch, traj, scores)
  pngs = drawn.save(f"{remote}/viz/eval_6")
  assert run_files.listdir(f"{remote}/viz/eval_6") == ["s0.png"]
  assert run_files.read(f"{remote}/viz/eval_6/s0.png", binary=True) == pngs[0]
