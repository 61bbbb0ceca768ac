"""Runs the nuScenes devkit's prediction metrics on cases in an .npz (reference only).

Not part of the project: needs `nuscenes-devkit==1.2.0` (installed with --no-deps) in a
separate environment. Only `nuscenes.eval.prediction.metrics` is exercised; the devkit's
module-level imports of map/rendering libraries are stubbed because these functions never
call them. Usage: `python nuscenes_devkit_runner.py cases.npz out.json`.
"""
import sys, json
from unittest import mock
class Stub(mock.MagicMock):
    __path__ = []
for name in ['cv2', 'matplotlib', 'matplotlib.pyplot', 'descartes', 'shapely', 'shapely.geometry', 'shapely.affinity', 'shapely.ops', 'pyquaternion', 'PIL', 'PIL.Image', 'tqdm', 'matplotlib.axes', 'matplotlib.patches', 'matplotlib.gridspec', 'pycocotools', 'sklearn', 'sklearn.metrics', 'scipy', 'scipy.spatial','scipy.spatial.transform', 'motmetrics', 'pandas', 'cachetools', 'fire', 'nuscenes.map_expansion', 'nuscenes.map_expansion.map_api', 'nuscenes.map_expansion.arcline_path_utils', 'nuscenes.map_expansion.bitmap', 'nuscenes.prediction.input_representation', 'nuscenes.prediction.input_representation.static_layers', 'nuscenes.utils.geometry_utils', 'nuscenes.utils.data_classes', 'nuscenes.utils.map_mask', 'nuscenes.lidarseg', 'nuscenes.lidarseg.lidarseg_utils', 'nuscenes.panoptic', 'nuscenes.panoptic.panoptic_utils', 'nuscenes.utils.color_map', 'nuscenes.utils.splits','nuscenes.scripts']:
    sys.modules.setdefault(name, Stub())
from nuscenes.eval.prediction import metrics as M
from nuscenes.eval.prediction.data_classes import Prediction
import numpy as np
data = np.load(sys.argv[1])
out = []
for i in range(int(data["n"])):
    pred, prob, gt = data[f"{i}/pred"], data[f"{i}/prob"], data[f"{i}/gt"]
    ks = [1, 5, 10]
    fns = [M.MinADEK(ks, [M.RowMean()]), M.MinFDEK(ks, [M.RowMean()]), M.MissRateTopK(ks, [M.RowMean()], tolerance=2)]
    rows = {f.name: [] for f in fns}
    for b in range(pred.shape[0]):
        p = Prediction("i", "s", pred[b], prob[b])
        for f in fns:
            rows[f.name].append(f(gt[b], p))
    res = {}
    for f in fns:
        agg = f.aggregators[0](np.concatenate([np.atleast_2d(x) for x in rows[f.name]]))
        for k, v in zip(ks, agg):
            res[f"{f.name}_{k}"] = float(v)
    out.append(res)
json.dump(out, open(sys.argv[2], "w"))
