"""End to end on the real WOMD record: pipeline Batch -> op layout -> metrics vs the op.

The official op's outputs on exactly these inputs are stored in
data/womd_official_real_record.json (make_official_golden.py).
"""

import json
import pathlib

import ml_collections
import numpy as np
import pytest

from pnf_jax.data import pipeline
from pnf_jax.metrics import womd
from pnf_jax.train import scoring

GOLDEN = pathlib.Path(__file__).resolve().parent / "data" / "womd_official_real_record.json"


def real_record_inputs(path) -> dict:
  """Op inputs from the pipeline's Batch of the record, with deterministic 6-mode predictions."""
  cfg = ml_collections.ConfigDict(dict(
      num_roadgraph_samples=20000, num_targets=8, num_agents=8, num_polylines=16,
      points_per_polyline=10, batch_size=2, eval_batch_size=2, shuffle_buffer=4, seed=0,
      skip_corrupt=False, parse_batch_size=2, num_parallel_calls=1))
  layout = pipeline.layout_from_config(cfg)
  (batch,) = list(pipeline.iterate_batches(str(path), cfg, layout, training=False, seed=0))
  future = np.asarray(batch.targets.future_xy)  # [B,T,80,2], target frame
  b, t = future.shape[:2]
  k = np.arange(6)[:, None, None]
  step = np.arange(80)[None, :, None] / 79.0
  # Mode k drifts sideways and along track by amounts around the miss thresholds.
  drift = np.concatenate([0.6 * k * step, (0.8 * k - 1.5) * step ** 2], axis=-1)
  trajectories = (future[:, :, None] + drift[None, None]).astype(np.float32)
  scores = np.tile(np.array([0.05, 0.3, 0.25, 0.2, 0.15, 0.05], np.float32), (b, t, 1))
  op = scoring.metric_inputs(batch, trajectories, scores, xp=np)
  op["scenario_id"] = np.array(batch.scenario_ids())
  return {k: np.asarray(v) for k, v in op.items()}


def test_real_record_through_pipeline_matches_official_op(womd_fixture):
  inputs = real_record_inputs(womd_fixture)
  assert inputs["prediction_ground_truth_indices_mask"][0].sum() == 8  # 7 vehicles, 1 cyclist
  assert not inputs["prediction_ground_truth_indices_mask"][1].any()  # eval padding row
  got = womd.motion_metrics(**inputs)
  want = json.loads(GOLDEN.read_text())
  for name, values in want.items():
    for metric, value in values.items():
      assert got[name][metric] == pytest.approx(value, rel=1e-5, abs=1e-6), (name, metric)
  # At 8 s mode 1 is off by (0.6, -0.7) m in the target frame, the closest of the 6 modes,
  # whatever the frame: the conversion to the global frame preserves distances.
  assert got["TYPE_VEHICLE_15"]["minFDE"] == pytest.approx(np.hypot(0.6, 0.7), abs=1e-3)
  assert got["TYPE_PEDESTRIAN_5"]["minADE"] == -1.0
