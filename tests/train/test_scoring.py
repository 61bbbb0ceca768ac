"""Batch + target-frame predictions -> the WOMD op's inputs and streamed records."""

import jax
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pnf_jax.data import batch as batch_lib
from pnf_jax.metrics import womd
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator
from pnf_jax.train import scoring


def _consistent_batch(b=8, t=2, seed=0):
  """A Batch whose targets' futures, in their own frames, are the GT futures exactly."""
  layout = batch_lib.BatchLayout(num_targets=t, num_agents=2, num_polylines=2,
                                 points_per_polyline=2)
  rng = np.random.default_rng(seed)
  batch = batch_lib.zeros_batch(layout, b)
  n = batch.tracks.trajectory.shape[1]
  heading = rng.uniform(-np.pi, np.pi, (b, n))
  speed = rng.uniform(0, 15, (b, n))
  steps = (np.arange(91) - 10) * 0.1
  d = np.stack([np.cos(heading), np.sin(heading)], -1)
  xy = (rng.uniform(-3000, 3000, (b, n, 1, 2))
        + (speed[..., None] * steps)[..., None] * d[:, :, None])
  gt = np.zeros((b, n, 91, 7), np.float32)
  gt[..., :2], gt[..., 2], gt[..., 3] = xy, 4.5, 2.0
  gt[..., 4] = heading[..., None]
  gt[..., 5:7] = (speed[..., None] * d)[:, :, None]
  slots = np.stack([rng.permutation(20)[:t] for _ in range(b)]).astype(np.int32)
  origin = np.take_along_axis(gt[:, :, 10, :2], slots[..., None], axis=1)
  head = np.take_along_axis(heading, slots, axis=1)
  future = (np.take_along_axis(gt[:, :, 11:, :2], slots[..., None, None], axis=1)
            - origin[:, :, None])
  c, s = np.cos(-head)[..., None], np.sin(-head)[..., None]
  local = np.stack([c * future[..., 0] - s * future[..., 1],
                    s * future[..., 0] + c * future[..., 1]], -1)
  batch = batch_lib.replace_fields(batch, {
      "tracks/trajectory": gt, "tracks/valid": np.ones((b, n, 91), bool),
      "tracks/object_id": np.arange(n, dtype=np.int32)[None].repeat(b, 0),
      "tracks/object_type": np.ones((b, n), np.int32), "targets/slot": slots,
      "targets/valid": np.ones((b, t), bool), "targets/type": np.ones((b, t), np.int32),
      "targets/frame_origin": origin.astype(np.float32),
      "targets/frame_heading": head.astype(np.float32),
      "scenario_valid": np.arange(b) < b - 1,  # the last row is eval padding
      "scenario_id": np.array([list(f"sc{i}".encode().ljust(32, b"\0")) for i in range(b)],
                              np.uint8)})
  return batch, local.astype(np.float32)


def test_metric_inputs_put_target_frame_predictions_in_the_global_frame():
  batch, local = _consistent_batch()
  trajectories = np.repeat(local[:, :, None], 6, axis=2)
  trajectories[:, :, 1:] += 5.0  # only mode 0 is exact
  scores = np.tile(np.linspace(0.5, 0.1, 6, dtype=np.float32), batch.targets.valid.shape + (1,))
  op = scoring.metric_inputs(batch, trajectories, scores, xp=np)
  assert op["prediction_trajectory"].shape == (8, 2, 6, 1, 16, 2)
  assert not op["prediction_ground_truth_indices_mask"][-1].any()  # padding row masked
  r = womd.motion_metrics(**op, scenario_id=batch.scenario_ids())
  for step in (5, 9, 15):
    assert r[f"TYPE_VEHICLE_{step}"]["minADE"] == pytest.approx(0.0, abs=2e-3)  # float32, 3 km
    assert r[f"TYPE_VEHICLE_{step}"]["MissRate"] == 0.0


def test_sharded_jitted_batch_evaluation_matches_host_path():
  batch, local = _consistent_batch(seed=1)
  rng = np.random.default_rng(0)
  trajectories = (local[:, :, None] + rng.normal(0, 1.5, (8, 2, 6, 80, 2))).astype(np.float32)
  scores = rng.random((8, 2, 6)).astype(np.float32)
  mesh = Mesh(np.array(jax.devices()), ("data",))
  shard = NamedSharding(mesh, PartitionSpec("data"))
  put = lambda x: jax.device_put(x, shard)
  acc = MotionMetricsAccumulator()
  records = scoring.group_records(jax.tree.map(put, batch), put(trajectories), put(scores))
  acc.add(records, batch.scenario_ids(), batch.scenario_valid)
  op = scoring.metric_inputs(batch, trajectories, scores, xp=np)
  want = womd.motion_metrics(**op, scenario_id=batch.scenario_ids())
  got = acc.result()
  for name, values in want.items():
    for metric, value in values.items():
      assert got[name][metric] == pytest.approx(value, rel=1e-4, abs=1e-4), (name, metric)
  assert len(acc.scenario_ids) == 7
