"""Streaming evaluation: accumulator merging, invariances, the jitted path and Batch input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pnf_jax.data import batch as batch_lib
from pnf_jax.metrics import womd
from pnf_jax.metrics.womd import groups as womd_groups, inputs as womd_inputs
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator
from tests.metrics.womd.cases import random_case

HYP = settings(max_examples=15, deadline=None)


def _rows(case, rows):
  return {k: v[rows] for k, v in case.items()}


def _accumulate(case):
  inputs, ids = womd_inputs.prepare_inputs(**case)
  acc = MotionMetricsAccumulator()
  acc.add(womd_groups.group_records(inputs, xp=np), ids)
  return acc


@HYP
@given(seed=st.integers(0, 10_000), batch=st.integers(2, 6), data=st.data())
def test_permuting_scenarios_gives_identical_results(seed, batch, data):
  case = random_case(seed, batch=batch, agents=5, groups=2, modes=6)
  perm = data.draw(st.permutations(range(batch)))
  assert womd.motion_metrics(**_rows(case, np.array(perm))) == womd.motion_metrics(**case)


@HYP
@given(seed=st.integers(0, 10_000), batch=st.integers(2, 6), data=st.data())
def test_split_and_merge_equals_whole(seed, batch, data):
  case = random_case(seed, batch=batch, agents=5, groups=2, modes=6,
                     per_group=1 + seed % 2)
  cut = data.draw(st.integers(1, batch - 1))
  parts = [_accumulate(_rows(case, np.arange(cut))),
           _accumulate(_rows(case, np.arange(cut, batch)))]
  merged = MotionMetricsAccumulator.merged(parts[::-1])
  assert merged.result() == _accumulate(case).result()


def test_save_load_round_trip_and_subsets(tmp_path):
  case = random_case(3, batch=5, agents=6, groups=3)
  acc = _accumulate(case)
  acc.save(tmp_path / "records.npz")
  loaded = MotionMetricsAccumulator.load(tmp_path / "records.npz")
  assert loaded.result() == acc.result()
  sub = ["s1", "s3"]
  assert acc.result(sub) == womd.motion_metrics(**_rows(case, np.array([1, 3])))
  table = acc.per_scenario()
  assert list(table["scenario_id"]) == [f"s{i}" for i in range(5)]
  assert table["minADE"].shape == (5, 3)
  acc.write_per_scenario(tmp_path / "per_scenario.csv")
  lines = (tmp_path / "per_scenario.csv").read_text().splitlines()
  assert lines[0].startswith("scenario_id,num_groups,minADE_5,minADE_9,minADE_15")
  assert len(lines) == 6 and lines[3].startswith("s2,")


@HYP
@given(seed=st.integers(0, 10_000))
def test_leave_one_out_means_equal_recomputing_without_each_scenario(seed):
  acc = _accumulate(random_case(seed, batch=6, agents=6, groups=3))
  ids = acc.scenario_ids[::-1][:5]  # any order, any subset
  left_out = acc.leave_one_out_means(ids)
  assert set(left_out) == set(acc.result())
  for i, skipped in enumerate(ids):
    res = acc.result([s for s in ids if s != skipped])
    for name, metrics in left_out.items():
      assert set(metrics) == {"minADE", "minFDE", "MissRate", "OverlapRate"}
      for metric, values in metrics.items():
        assert values[i] == pytest.approx(res[name][metric], rel=1e-5, abs=1e-6), (name, metric)


@HYP
@given(seed=st.integers(0, 10_000), num_blocks=st.integers(2, 5))
def test_leave_block_out_aps_equal_recomputing_without_each_block(seed, num_blocks):
  acc = _accumulate(random_case(seed, batch=7, agents=6, groups=3, per_group=1 + seed % 2))
  ids = acc.scenario_ids[::-1][:6]  # any order, any subset
  block = np.random.default_rng(seed).permutation(len(ids)) % num_blocks
  left_out = acc.leave_block_out_aps(ids, block, num_blocks)
  assert set(left_out) == set(acc.result())
  for j in range(num_blocks):
    res = acc.result([s for s, b in zip(ids, block) if b != j])
    for name, metrics in left_out.items():
      assert set(metrics) == {"mAP", "SoftmAP"}
      for metric, values in metrics.items():
        assert values[j] == pytest.approx(res[name][metric], rel=1e-5, abs=1e-6), (name, metric)


def test_empty_accumulator_reports_absent_types():
  r = MotionMetricsAccumulator().result()
  assert r["TYPE_VEHICLE_5"]["minADE"] == -1.0 and r["leaderboard"]["mAP"] == -1.0


def test_jitted_float32_path_matches_exact_path():
  fn = jax.jit(lambda d: womd_groups.group_records(womd_inputs.resolve_inputs(jnp, **d), xp=jnp))
  for seed in (0, 1, 2):
    case = random_case(seed, batch=4, agents=8, groups=3, per_group=2, modes=8,
                       negative_scores=seed == 2)
    ids = list(case.pop("scenario_id"))
    acc = MotionMetricsAccumulator()
    acc.add(fn({k: jnp.asarray(v) for k, v in case.items()}), ids)
    got, want = acc.result(), womd.motion_metrics(**case, scenario_id=ids)
    for name, values in want.items():
      for metric, value in values.items():
        assert got[name][metric] == pytest.approx(value, rel=1e-4, abs=1e-5), (name, metric)


def _consistent_batch(b=8, t=2, seed=0):
  """A Batch whose targets' futures, in their own frames, are the GT futures exactly."""
  layout = batch_lib.BatchLayout(num_targets=t, num_agents=2, num_polylines=2,
                                 points_per_polyline=2)
  rng = np.random.default_rng(seed)
  batch = batch_lib.zeros_batch(layout, b)
  n = batch.gt_trajectory.shape[1]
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
  batch = dataclasses.replace(
      batch, gt_trajectory=gt, gt_valid=np.ones((b, n, 91), bool),
      object_id=np.arange(n, dtype=np.int32)[None].repeat(b, 0),
      object_type=np.ones((b, n), np.int32), target_slot=slots,
      target_valid=np.ones((b, t), bool), target_type=np.ones((b, t), np.int32),
      frame_origin=origin.astype(np.float32), frame_heading=head.astype(np.float32),
      scenario_valid=np.arange(b) < b - 1,  # the last row is eval padding
      scenario_id=np.array([list(f"sc{i}".encode().ljust(32, b"\0")) for i in range(b)],
                           np.uint8))
  return batch, local.astype(np.float32)


def test_predictions_to_metric_inputs_puts_target_frame_predictions_in_the_global_frame():
  batch, local = _consistent_batch()
  trajectories = np.repeat(local[:, :, None], 6, axis=2)
  trajectories[:, :, 1:] += 5.0  # only mode 0 is exact
  scores = np.tile(np.linspace(0.5, 0.1, 6, dtype=np.float32), batch.target_valid.shape + (1,))
  op = womd.predictions_to_metric_inputs(batch, trajectories, scores, xp=np)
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
  records = womd.batch_group_records(jax.tree.map(put, batch), put(trajectories), put(scores))
  acc.add(records, batch.scenario_ids(), batch.scenario_valid)
  op = womd.predictions_to_metric_inputs(batch, trajectories, scores, xp=np)
  want = womd.motion_metrics(**op, scenario_id=batch.scenario_ids())
  got = acc.result()
  for name, values in want.items():
    for metric, value in values.items():
      assert got[name][metric] == pytest.approx(value, rel=1e-4, abs=1e-4), (name, metric)
  assert len(acc.scenario_ids) == 7
