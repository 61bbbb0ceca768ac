"""Runs the nuScenes devkit's prediction metrics on cases in an .npz (reference only).

Not part of the project: needs `nuscenes-devkit==1.2.0` (installed with --no-deps) in a
separate environment. Only `nuscenes.eval.prediction.metrics` is exercised; the devkit's
module-level imports of map/rendering libraries are stubbed because these functions never
call them. Usage: `python nuscenes_devkit_runner.py cases.npz out.json`.
"""

import json
import sys
from unittest import mock

import numpy as np

STUBBED = [
    "cv2", "matplotlib", "matplotlib.pyplot", "descartes", "shapely", "shapely.geometry",
    "shapely.affinity", "shapely.ops", "pyquaternion", "PIL", "PIL.Image", "tqdm",
    "matplotlib.axes", "matplotlib.patches", "matplotlib.gridspec", "pycocotools", "sklearn",
    "sklearn.metrics", "scipy", "scipy.spatial", "scipy.spatial.transform", "motmetrics",
    "pandas", "cachetools", "fire", "nuscenes.map_expansion", "nuscenes.map_expansion.map_api",
    "nuscenes.map_expansion.arcline_path_utils", "nuscenes.map_expansion.bitmap",
    "nuscenes.prediction.input_representation",
    "nuscenes.prediction.input_representation.static_layers", "nuscenes.utils.geometry_utils",
    "nuscenes.utils.data_classes", "nuscenes.utils.map_mask", "nuscenes.lidarseg",
    "nuscenes.lidarseg.lidarseg_utils", "nuscenes.panoptic",
    "nuscenes.panoptic.panoptic_utils", "nuscenes.utils.color_map", "nuscenes.utils.splits",
    "nuscenes.scripts",
]


class _Stub(mock.MagicMock):
  __path__ = []  # lets "import a.b" resolve below a stubbed package


def main(src: str, dst: str) -> None:
  for name in STUBBED:
    sys.modules.setdefault(name, _Stub())
  # pylint: disable=import-outside-toplevel
  from nuscenes.eval.prediction import metrics as devkit
  from nuscenes.eval.prediction.data_classes import Prediction
  data = np.load(src)
  ks = [1, 5, 10]
  out = []
  for i in range(int(data["n"])):
    pred, prob, gt = data[f"{i}/pred"], data[f"{i}/prob"], data[f"{i}/gt"]
    # The challenge config's functions; tolerance 2 names the metric MissRateTopK_2.
    fns = [devkit.MinADEK(ks, [devkit.RowMean()]), devkit.MinFDEK(ks, [devkit.RowMean()]),
           devkit.MissRateTopK(ks, [devkit.RowMean()], tolerance=2)]
    rows = {f.name: [] for f in fns}
    for b in range(pred.shape[0]):
      prediction = Prediction("instance", "sample", pred[b], prob[b])
      for f in fns:
        rows[f.name].append(np.atleast_2d(f(gt[b], prediction)))
    result = {}
    for f in fns:
      for k, value in zip(ks, f.aggregators[0](np.concatenate(rows[f.name]))):
        result[f"{f.name}_{k}"] = float(value)
    out.append(result)
  with open(dst, "w") as fh:
    json.dump(out, fh)


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2])
