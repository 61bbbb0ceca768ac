"""Agreement with the official WOMD `MotionMetrics` op on stored inputs and its outputs.

The inputs (the random suite of cases.py plus every scene of test_rules.py) and the
op's five returned metrics were produced by make_official_golden.py with the real op
(waymo-open-dataset-tf-2-12-0 1.6.7, TF 2.13, Python 3.10). The op does not return soft mAP.
"""

import json
import pathlib

import numpy as np

from pnf_jax.metrics import womd

DATA = pathlib.Path(__file__).resolve().parent / "data"


def _cases():
  data = np.load(DATA / "womd_official_cases.npz")
  names = ("prediction_trajectory", "prediction_score", "ground_truth_trajectory",
           "ground_truth_is_valid", "prediction_ground_truth_indices",
           "prediction_ground_truth_indices_mask", "object_type", "object_id", "scenario_id")
  return [{k: data[f"{i}/{k}"] for k in names} for i in range(int(data["num_cases"]))]


def test_matches_official_op_on_every_stored_case():
  cases = _cases()
  official = json.loads((DATA / "womd_official_outputs.json").read_text())
  assert len(cases) == len(official) > 50
  mismatches = []
  for i, (case, want) in enumerate(zip(cases, official)):
    got = womd.motion_metrics(**case)
    for name, values in want.items():
      for metric, value in values.items():
        if not np.isclose(got[name][metric], value, rtol=1e-5, atol=1e-6):
          mismatches.append((i, name, metric, value, got[name][metric]))
  assert not mismatches, mismatches[:10]


def test_stored_cases_exercise_the_interesting_regimes():
  official = json.loads((DATA / "womd_official_outputs.json").read_text())
  values = {m: [v[m] for r in official for v in r.values()] for m in official[0][
      "TYPE_VEHICLE_5"]}
  for metric in ("MissRate", "OverlapRate", "mAP"):
    vals = np.array(values[metric])
    assert np.any((vals > 0) & (vals < 1)), metric  # not only 0/1 or absent
  assert np.any(np.array(values["minADE"]) == -1.0)  # absent types
