"""The predictions file: global-frame modes per target, readable back, padding dropped."""

import json

import numpy as np
import pytest

from pnf_jax.train import predict
from pnf_jax.data.batch import BatchLayout, random_batch

LAYOUT = BatchLayout(num_targets=3, num_agents=4, num_polylines=2, points_per_polyline=2)


def test_write_read_round_trip_keeps_only_real_targets(tmp_path):
  batch = random_batch(LAYOUT, 2, seed=3)
  batch.scenario_id[:] = 0
  batch.scenario_id[0, :2] = list(b"s0")
  batch.scenario_id[1, :2] = list(b"s1")
  batch.targets.valid[:] = [[True, False, True], [True, True, True]]
  batch.scenario_valid[:] = [True, False]  # row 1 is eval padding
  batch.targets.slot[:] = [[5, 0, 7], [1, 2, 3]]
  batch.targets.frame_heading[:] = 0.0
  traj = np.random.default_rng(0).normal(size=(2, 3, 6, 80, 2)).astype(np.float32)
  scores = np.random.default_rng(1).random((2, 3, 6)).astype(np.float32)
  path = str(tmp_path / "p.npz")
  with predict.PredictionWriter(path, metadata={"checkpoint_step": 12}) as writer:
    writer.add(batch, traj, scores)
  got = predict.read_predictions(path)
  assert len(got) == 2
  assert got.scenario_id.tolist() == ["s0", "s0"]
  assert got.target_slot.tolist() == [5, 7]
  np.testing.assert_array_equal(got.object_id, batch.tracks.object_id[0, [5, 7]])
  np.testing.assert_allclose(got.trajectory[1], traj[0, 2] + batch.targets.frame_origin[0, 2],
                             rtol=1e-6)
  np.testing.assert_array_equal(got.score, scores[0, [0, 2]])
  np.testing.assert_array_equal(got.gt_trajectory[0], batch.tracks.trajectory[0, 5])
  assert got.gt_valid.shape == (2, 91)
  assert got.metadata == {"format": predict.FORMAT_VERSION, "checkpoint_step": 12}


def test_failed_run_writes_no_file(tmp_path):
  path = tmp_path / "p.npz"
  with pytest.raises(RuntimeError):
    with predict.PredictionWriter(str(path)):
      raise RuntimeError("eval crashed")
  assert not path.exists()


def test_foreign_file_is_rejected(tmp_path):
  np.savez(tmp_path / "x.npz", a=np.zeros(3))
  with pytest.raises(ValueError, match="not a pnf_jax predictions file"):
    predict.read_predictions(str(tmp_path / "x.npz"))
  np.savez(tmp_path / "y.npz", metadata=np.array(json.dumps({"format": "v0"})))
  with pytest.raises(ValueError, match="format 'v0'"):
    predict.read_predictions(str(tmp_path / "y.npz"))
