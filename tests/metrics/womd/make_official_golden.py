"""Regenerates tests/metrics/womd/data/womd_official_*.{npz,json} with the official WOMD op.

Cases: the random suite of cases.py and every hand-built scene of test_rules.py.

Needs a Python 3.10 environment with the official wheel (see official_op_runner.py):
  python tests/metrics/make_official_golden.py /path/to/py310/bin/python
The inputs are stored (not regenerated from seeds at test time) so the comparison does not
depend on numpy's random streams.
"""

import os
import pathlib
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from tests.metrics.womd.cases import case_suite  # noqa: E402

CASES = HERE / "data" / "womd_official_cases.npz"
OUTPUTS = HERE / "data" / "womd_official_outputs.json"
REAL_RECORD = HERE.parents[2].parent / "shared" / "fixtures" / "womd" / "motion_data_one_example.tfrecord"
REAL_OUTPUTS = HERE / "data" / "womd_official_real_record.json"


def rule_scenes() -> list[dict]:
  """The hand-built scenes of test_rules.py, with the op's default ids made explicit."""
  import pytest  # pylint: disable=import-outside-toplevel
  from pnf_jax.metrics import womd  # pylint: disable=import-outside-toplevel
  from tests.metrics.womd import scenes as womd_scenes  # pylint: disable=import-outside-toplevel
  pytest.main(["-q", "-p", "no:cacheprovider", str(HERE / "test_rules.py")])
  out = []
  for case in womd_scenes.RECORDED:
    case = dict(case)
    b, a = case["object_type"].shape
    case.setdefault("object_id", np.broadcast_to(np.arange(a), (b, a)).copy())
    case.setdefault("scenario_id", np.array([str(i) for i in range(b)]))
    try:
      womd.motion_metrics(**case)
    except ValueError:
      continue  # the op would abort on these
    out.append(case)
  return out


def main(official_python: str) -> None:
  cases = case_suite() + rule_scenes()
  flat = {"num_cases": np.array(len(cases))}
  for i, case in enumerate(cases):
    for key, value in case.items():
      flat[f"{i}/{key}"] = value
  np.savez_compressed(CASES, **flat)
  env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "TF_CPP_MIN_LOG_LEVEL": "3"}
  subprocess.run([official_python, str(HERE / "official_op_runner.py"), str(CASES),
                  str(OUTPUTS)], check=True, env=env)
  print(f"wrote {CASES} and {OUTPUTS} ({len(cases)} cases)")
  if REAL_RECORD.exists():
    import json  # pylint: disable=import-outside-toplevel
    import tempfile  # pylint: disable=import-outside-toplevel
    from tests.metrics.womd.test_real_record import real_record_inputs  # pylint: disable=import-outside-toplevel
    with tempfile.TemporaryDirectory() as tmp:
      real = real_record_inputs(REAL_RECORD)
      flat = {"num_cases": np.array(1), **{f"0/{k}": v for k, v in real.items()}}
      np.savez(f"{tmp}/real.npz", **flat)
      subprocess.run([official_python, str(HERE / "official_op_runner.py"), f"{tmp}/real.npz",
                      f"{tmp}/real.json"], check=True, env=env)
      with open(f"{tmp}/real.json") as f:
        REAL_OUTPUTS.write_text(json.dumps(json.load(f)[0], indent=1))
    print(f"wrote {REAL_OUTPUTS}")


if __name__ == "__main__":
  main(sys.argv[1])
