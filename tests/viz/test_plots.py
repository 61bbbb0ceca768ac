"""The comparison chart: its bars are the results, its error bars the standard errors."""

import numpy as np
from PIL import Image

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.viz import plots


def _result(offset):
  out = {}
  for i, (key, _) in enumerate(plots.breakdowns()):
    out[key] = {m: float(i + offset) for m in cfg.METRIC_NAMES}
  out["TYPE_CYCLIST_15"] = {m: -1.0 for m in cfg.METRIC_NAMES}  # no cyclist at 8 s
  return out


def test_bars_hold_each_breakdown_with_its_error_and_skip_empty_ones(tmp_path):
  results = {"baseline": _result(1.0), "pnf": _result(0.5)}
  ses = {n: {k: {m: 0.1 * (j + 1) for m in cfg.METRIC_NAMES} for k, _ in plots.breakdowns()}
         for j, n in enumerate(results)}
  bars = plots.comparison_bars(results, ses)
  keys = [k for k, _ in plots.breakdowns()]
  assert len(keys) == 9 and bars["minADE"]["keys"] == [k for k in keys if k != "TYPE_CYCLIST_15"]
  assert bars["minADE"]["labels"][:3] == ["vehicle 3s", "vehicle 5s", "vehicle 8s"]
  np.testing.assert_allclose(bars["minADE"]["values"]["pnf"], np.arange(8) + 0.5)
  np.testing.assert_allclose(bars["mAP"]["errors"]["pnf"], 0.2)
  path = plots.write_comparison(str(tmp_path / "c.png"), results, ses, "SYNTHETIC")
  with Image.open(path) as im:
    assert im.size == (1000, 1040)
