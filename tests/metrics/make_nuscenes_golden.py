"""Regenerates tests/metrics/data/nuscenes_devkit_*.{npz,json} with the nuScenes devkit.

  python tests/metrics/make_nuscenes_golden.py /path/to/python-with-devkit
Cases with tied probabilities use at most 12 modes: for more, the devkit's default
(introsort) argsort orders ties differently across numpy versions (see nuscenes.py).
"""

import os
import pathlib
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
CASES = HERE / "data" / "nuscenes_devkit_cases.npz"
OUTPUTS = HERE / "data" / "nuscenes_devkit_outputs.json"


def cases():
  out = []
  for i, m in enumerate([1, 2, 3, 5, 6, 10, 12, 25, 25]):
    rng = np.random.default_rng(i)
    pred = rng.normal(0, 2.5, (5, m, 12, 2))
    gt = rng.normal(0, 2.5, (5, 12, 2))
    prob = rng.random((5, m)) if m > 12 else np.round(rng.random((5, m)), 1)  # ties if <= 12
    if m == 3:  # a point exactly 2 m off the GT
      pred[0, 0] = gt[0]
      pred[0, 0, 4, 0] += 2.0
    out.append((pred, prob, gt))
  return out


def main(python: str) -> None:
  flat = {"n": np.array(len(cases()))}
  for i, (pred, prob, gt) in enumerate(cases()):
    flat[f"{i}/pred"], flat[f"{i}/prob"], flat[f"{i}/gt"] = pred, prob, gt
  np.savez_compressed(CASES, **flat)
  subprocess.run([python, str(HERE / "nuscenes_devkit_runner.py"), str(CASES), str(OUTPUTS)],
                 check=True, env={"PATH": os.environ.get("PATH", "/usr/bin:/bin")})
  print(f"wrote {CASES} and {OUTPUTS}")


if __name__ == "__main__":
  main(sys.argv[1])
