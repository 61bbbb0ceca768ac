"""Opt-in: fresh random cases against the live official op (skipped unless configured).

Set PNF_WOMD_OFFICIAL_PYTHON to a Python 3.10 interpreter with the official wheel (see
official_op_runner.py) to run it; the stored-output tests cover CI.
"""

import json
import os
import subprocess

import numpy as np
import pytest

from pnf_jax.metrics import womd
from tests.metrics.womd.cases import random_case

OFFICIAL_PYTHON = os.environ.get("PNF_WOMD_OFFICIAL_PYTHON", "")


@pytest.mark.skipif(not OFFICIAL_PYTHON, reason="PNF_WOMD_OFFICIAL_PYTHON not set")
def test_fresh_random_cases_match_live_official_op(tmp_path):
  rng = np.random.default_rng()
  cases = []
  while len(cases) < 60:
    g, n = int(rng.integers(1, 5)), int(rng.choice([1, 2]))
    case = random_case(int(rng.integers(1 << 30)), batch=int(rng.integers(1, 6)),
                       agents=max(g * n, int(rng.integers(2, 12))), groups=g, per_group=n,
                       modes=int(rng.choice([1, 2, 6, 7, 10])),
                       p_invalid=float(rng.choice([0.0, 0.1, 0.4])),
                       duplicate_ids=bool(rng.random() < 0.2),
                       negative_scores=bool(rng.random() < 0.2))
    try:
      womd.motion_metrics(**case)
    except ValueError:
      continue  # the op aborts on these
    cases.append(case)
  flat = {"num_cases": np.array(len(cases))}
  for i, case in enumerate(cases):
    flat.update({f"{i}/{k}": v for k, v in case.items()})
  np.savez(tmp_path / "cases.npz", **flat)
  runner = os.path.join(os.path.dirname(__file__), "official_op_runner.py")
  subprocess.run([OFFICIAL_PYTHON, runner, str(tmp_path / "cases.npz"), str(tmp_path / "o.json")],
                 check=True, env={"PATH": os.environ.get("PATH", ""), "TF_CPP_MIN_LOG_LEVEL": "3"})
  official = json.loads((tmp_path / "o.json").read_text())
  for i, (case, want) in enumerate(zip(cases, official)):
    got = womd.motion_metrics(**case)
    for name, values in want.items():
      for metric, value in values.items():
        assert got[name][metric] == pytest.approx(value, rel=1e-5, abs=1e-6), (i, name, metric)
