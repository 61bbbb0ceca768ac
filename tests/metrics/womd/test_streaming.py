"""Streaming evaluation: accumulator merging, invariances and the jitted path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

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
