"""nuScenes devkit metrics: hand-computable cases for each rule of METRICS.md part B."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pnf_jax.metrics import nuscenes

GT = np.zeros((1, 12, 2))


def modes(*offsets):
  """Modes that sit a constant (dx, 0) from the zero GT; [1,M,12,2]."""
  return np.stack([np.tile([dx, 0.0], (12, 1)) for dx in offsets])[None]


def test_topk_uses_probability_ranking_and_k_above_m_uses_all_modes():
  pred = modes(3.0, 1.0, 0.5)
  r = nuscenes.prediction_metrics(pred, [[0.5, 0.3, 0.2]], GT, ks=(1, 2, 10))
  assert r["MinADEK_1"] == 3.0 and r["MinFDEK_1"] == 3.0
  assert r["MinADEK_2"] == 1.0
  assert r["MinADEK_10"] == 0.5 and r["MissRateTopK_2_10"] == 0.0
  assert r["MissRateTopK_2_1"] == 1.0 and r["MissRateTopK_2_2"] == 0.0


def test_ties_go_to_the_higher_mode_index_first():
  r = nuscenes.prediction_metrics(modes(1.0, 2.0), [[0.5, 0.5]], GT, ks=(1,))
  assert r["MinADEK_1"] == 2.0


def test_probabilities_only_rank_they_are_not_normalised():
  a = nuscenes.prediction_metrics(modes(1.0, 2.0), [[3.0, 7.0]], GT, ks=(1,))
  b = nuscenes.prediction_metrics(modes(1.0, 2.0), [[-5.0, 10.0]], GT, ks=(1,))
  assert a == b and a["MinADEK_1"] == 2.0


def test_miss_is_max_over_all_points_and_two_metres_exactly_is_a_miss():
  pred = modes(0.0, 0.0)
  pred[0, 0, 3] = [2.0, 0.0]  # one point exactly 2 m off, final point exact
  pred[0, 1, 3] = [np.nextafter(2.0, 0.0), 0.0]
  r = nuscenes.prediction_metrics(pred, [[0.9, 0.1]], GT, ks=(1, 2))
  assert r["MissRateTopK_2_1"] == 1.0 and r["MinFDEK_1"] == 0.0
  assert r["MissRateTopK_2_2"] == 0.0


def test_ade_fde_means_and_row_mean_over_agents():
  pred = np.zeros((2, 1, 12, 2))
  pred[0, 0, :, 0] = np.arange(12)  # ADE 5.5, FDE 11
  pred[1, 0, -1, 1] = 4.0  # ADE 1/3, FDE 4
  r = nuscenes.prediction_metrics(pred, np.ones((2, 1)), np.zeros((2, 12, 2)))
  assert r["MinADEK_1"] == pytest.approx((5.5 + 4.0 / 12) / 2)
  assert r["MinFDEK_5"] == pytest.approx((11 + 4) / 2)  # single mode: k > M uses it
  assert r["MissRateTopK_2_10"] == 1.0


def test_bad_input_raises():
  with pytest.raises(ValueError, match="25"):
    nuscenes.prediction_metrics(np.zeros((1, 26, 12, 2)), np.ones((1, 26)), GT)
  with pytest.raises(ValueError, match="finite"):
    nuscenes.prediction_metrics(modes(np.nan), [[1.0]], GT)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(1, 25))
def test_matches_a_per_agent_transcription_of_the_devkit(seed, m):
  rng = np.random.default_rng(seed)
  b = 4
  pred = rng.normal(0, 3, (b, m, 12, 2))
  prob = np.round(rng.random((b, m)), 1)  # ties
  gt = rng.normal(0, 3, (b, 12, 2))
  got = nuscenes.prediction_metrics(pred, prob, gt)
  rows = {key: [] for key in got}
  for i in range(b):  # the devkit's per-prediction statements
    order = np.flip(prob[i].argsort(kind="stable"))
    d = np.linalg.norm(pred[i] - gt[i], axis=-1)[order]
    for k in (1, 5, 10):
      top = d[:min(k, m)]
      rows[f"MinADEK_{k}"].append(top.mean(axis=1).min())
      rows[f"MinFDEK_{k}"].append(top[:, -1].min())
      rows[f"MissRateTopK_2_{k}"].append(float(np.all(top.max(axis=1) >= 2.0)))
  for key, values in rows.items():
    assert got[key] == pytest.approx(np.mean(values), rel=1e-12)


def test_matches_stored_devkit_outputs():
  """Outputs of nuscenes-devkit 1.2.0 itself (make_nuscenes_golden.py) on stored inputs."""
  import json
  import pathlib
  data_dir = pathlib.Path(__file__).resolve().parent / "data"
  data = np.load(data_dir / "nuscenes_devkit_cases.npz")
  want = json.loads((data_dir / "nuscenes_devkit_outputs.json").read_text())
  assert len(want) == int(data["n"]) > 5
  for i, expected in enumerate(want):
    got = nuscenes.prediction_metrics(data[f"{i}/pred"], data[f"{i}/prob"], data[f"{i}/gt"])
    assert got == pytest.approx(expected, rel=1e-12), i
