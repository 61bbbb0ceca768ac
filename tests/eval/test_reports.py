"""Standard errors, the hardest split and comparison tables on hand-built runs."""

import json

import numpy as np
import pytest

from pnf_jax.eval import hardest, report, stderr, tables
from pnf_jax.metrics import womd
from tests.metrics.womd.scenes import future_2hz, scene, stack_scenes, track

DATASET = "synthetic WOMD-format data (test)"


def run(offsets, types=None, ids=None):
  """One scenario per offset: a straight vehicle predicted `offset` metres to its side."""
  scenes = []
  for i, dy in enumerate(offsets):
    gt = track(y0=0.0, speed=8.0)
    pred = future_2hz(gt)[None, None, None] + np.array([0.0, dy], np.float32)
    scenes.append(scene([gt], pred, types=None if types is None else [types[i]]))
  inputs = stack_scenes(*scenes)
  inputs["scenario_id"] = np.array(ids or [f"sc{i:02d}" for i in range(len(offsets))])
  return womd.motion_metrics_accumulator(**inputs)


def test_delete_one_jackknife_of_a_mean_is_std_over_sqrt_n():
  offsets = np.random.default_rng(0).uniform(0, 4, 12)
  acc = run(offsets)
  se = stderr.jackknife_standard_errors(acc, num_blocks=12)["leaderboard"]
  # One group per scenario, ADE = offset at every horizon: the headline is a plain mean.
  assert se["minADE"] == pytest.approx(np.std(offsets, ddof=1) / np.sqrt(12), rel=1e-5)
  assert se["minFDE"] == pytest.approx(se["minADE"], rel=1e-5)
  # The means are delete-one whatever the blocks; the blocks serve mAP and SoftmAP.
  blocks = stderr.jackknife_standard_errors(acc, num_blocks=4, seed=1)["leaderboard"]
  assert blocks["minADE"] == pytest.approx(se["minADE"], rel=1e-9)
  assert set(blocks) == set(se) == {"minADE", "minFDE", "MissRate", "OverlapRate", "mAP",
                                     "SoftmAP"}
  with pytest.raises(ValueError):
    stderr.jackknife_standard_errors(run([1.0]))


def test_standard_errors_do_not_depend_on_the_evaluation_order():
  offsets = np.random.default_rng(1).uniform(0, 6, 30)  # misses and hits: mAP varies
  types = [1, 2, 3] * 10
  forward = run(offsets, types)
  backward = womd.MotionMetricsAccumulator()
  for i in reversed(range(30)):  # the same scenarios, added in the other order
    backward.merge(run(offsets[i:i + 1], types[i:i + 1], ids=[f"sc{i:02d}"]))
  assert backward.scenario_ids[0] == "sc29"
  se_f = stderr.jackknife_standard_errors(forward, num_blocks=7)["leaderboard"]
  se_b = stderr.jackknife_standard_errors(backward, num_blocks=7)["leaderboard"]
  assert se_f["mAP"] > 0
  for k in se_f:
    assert se_b[k] == pytest.approx(se_f[k], rel=1e-9, abs=1e-12), k
  paired = stderr.paired_difference_stderr(forward, run(offsets * 0.5, types),
                                           ("minADE", "mAP"), num_blocks=7)
  assert paired["minADE"] > 0 and np.isfinite(paired["mAP"])


def test_per_type_paired_stderr_is_the_delete_one_jackknife_of_that_types_difference():
  rng = np.random.default_rng(2)
  offsets, types = rng.uniform(0, 4, 16), [1, 2] * 8
  base, other = run(offsets, types), run(offsets * rng.uniform(0.3, 1.0, 16), types)
  got = stderr.paired_difference_stderrs(base, other, ("minADE", "mAP"),
                                         ("leaderboard", "VEHICLE", "PEDESTRIAN"), num_blocks=4)
  ids = base.scenario_ids
  for name in ("VEHICLE", "PEDESTRIAN"):
    diffs = []
    for skipped in ids:  # brute force: recompute both runs without each scenario
      kept = [s for s in ids if s != skipped]
      diffs.append(stderr.breakdown_value(other.result(kept), name, "minADE")
                   - stderr.breakdown_value(base.result(kept), name, "minADE"))
    diffs = np.array(diffs)
    want = np.sqrt((len(ids) - 1) / len(ids) * np.sum((diffs - diffs.mean()) ** 2))
    assert got[name]["minADE"] == pytest.approx(want, rel=1e-5)
    assert np.isfinite(got[name]["mAP"])
  assert got["leaderboard"] == stderr.paired_difference_stderr(base, other, ("minADE", "mAP"),
                                                               num_blocks=4)
  assert got["VEHICLE"]["minADE"] != pytest.approx(got["PEDESTRIAN"]["minADE"])
  with pytest.raises(KeyError, match="TRUCK"):
    stderr.breakdown_value(base.result(), "TRUCK", "minADE")


def test_a_type_in_one_scenario_leaves_the_leaderboard_when_that_scenario_is_left_out():
  acc = run([1.0, 2.0, 0.5, 3.0], [1, 1, 2, 3])  # one cyclist scenario: sc03
  left_out = acc.leave_one_out_means(acc.scenario_ids)["leaderboard"]["minADE"]
  for i, skipped in enumerate(acc.scenario_ids):
    kept = [s for s in acc.scenario_ids if s != skipped]
    assert left_out[i] == pytest.approx(acc.result(kept)["leaderboard"]["minADE"], rel=1e-6)
  # Without sc03, two types: mean(mean(1, 2), 0.5).
  assert left_out[3] == pytest.approx((1.5 + 0.5) / 2, rel=1e-6)


def test_hardest_split_is_top_fraction_of_reference_minade_and_uses_same_subset():
  offsets = np.arange(20, dtype=float) * 0.2  # sc19 worst, then sc18
  base, better = run(offsets), run(offsets * 0.5)
  assert hardest.hardest_scenarios(base, 0.1) == ["sc19", "sc18"]
  np.testing.assert_allclose(base.per_scenario()["minADE"][:, 2], offsets, rtol=1e-5, atol=1e-6)
  subset, res = hardest.hardest_split_results({"base": base, "better": better}, "base", 0.1)
  assert subset == ["sc19", "sc18"]
  assert res["base"]["leaderboard"]["minADE"] == pytest.approx((3.8 + 3.6) / 2, rel=1e-5)
  assert res["better"]["leaderboard"]["minADE"] == pytest.approx((1.9 + 1.8) / 2, rel=1e-5)
  with pytest.raises(ValueError, match="lacks"):
    hardest.hardest_split_results({"base": base, "short": run(offsets[:5])}, "base")


def test_comparison_table_deltas_breakdowns_markdown_and_json():
  types = [1, 2] * 5
  base = run(np.full(10, 2.0), types).result()
  pnf = run(np.full(10, 1.0), types).result()
  table = tables.comparison({"+PnF": pnf, "Wayformer": base}, "Wayformer", DATASET,
                            stderrs={"Wayformer": {"minADE": 0.01}}, title="t")
  assert table["runs"] == ["Wayformer", "+PnF"]
  assert table["delta_percent"]["+PnF"]["leaderboard"]["minADE"] == pytest.approx(-50.0)
  assert table["values"]["Wayformer"]["PEDESTRIAN"]["minADE"] == pytest.approx(2.0)
  assert table["values"]["Wayformer"]["CYCLIST"]["minADE"] == -1.0  # absent type
  assert table["values"]["+PnF"]["8s"]["MissRate"] == 0.0
  md = tables.to_markdown(table, ("leaderboard", "PEDESTRIAN", "CYCLIST", "3s"))
  assert DATASET in md and "| Δ +PnF | -50.00% (better)" in md and "±0.010" in md
  assert "**CYCLIST**" in md and "| Wayformer | - |" in md
  back = json.loads(tables.to_json(table))
  assert back["delta_percent"]["+PnF"]["CYCLIST"]["minADE"] is None  # NaN -> null
  with pytest.raises(ValueError, match="baseline"):
    tables.comparison({"a": base}, "b", DATASET)


def test_report_cli_writes_markdown_and_json(tmp_path, capsys):
  offsets = np.linspace(0.1, 3.0, 20)
  run(offsets).save(tmp_path / "base.npz")
  run(offsets * 0.8).save(tmp_path / "pnf.npz")
  report.main(["--run", f"Wayformer={tmp_path / 'base.npz'}", "--run",
               f"+PnF={tmp_path / 'pnf.npz'}", "--baseline", "Wayformer", "--dataset", DATASET,
               "--out", str(tmp_path / "out" / "womd"), "--stderr-blocks", "5"])
  md = (tmp_path / "out" / "womd.md").read_text()
  data = json.loads((tmp_path / "out" / "womd.json").read_text())
  assert "Hardest 10% of scenarios by Wayformer's minADE (2 scenarios)" in md
  assert data["hardest_scenarios"] == ["sc19", "sc18"]
  assert data["overall"]["delta_percent"]["+PnF"]["leaderboard"]["minADE"] == pytest.approx(
      -20.0, rel=1e-4)
  assert data["overall"]["stderr"]["Wayformer"]["minADE"] > 0
  assert DATASET in capsys.readouterr().out


def test_report_refuses_runs_of_other_scenarios_unless_told_to_intersect(tmp_path, capsys):
  offsets = np.linspace(0.1, 3.0, 20)
  run(offsets).save(tmp_path / "base.npz")
  run(offsets[:10] * 0.8).save(tmp_path / "half.npz")  # the first 10 scenarios only
  run(offsets[:1]).save(tmp_path / "one.npz")
  def main(*runs, extra=()):
    args = [a for name, path in runs for a in ("--run", f"{name}={tmp_path / path}")]
    return report.main(args + ["--baseline", "base", "--dataset", DATASET,
                               "--out", str(tmp_path / "out" / "r"), *extra])
  with pytest.raises(SystemExit) as stop:
    main(("base", "base.npz"), ("half", "half.npz"))
  err = capsys.readouterr().err
  assert stop.value.code == 2 and "different scenarios" in err and "'half': 10 scenarios" in err
  assert not (tmp_path / "out").exists()
  main(("base", "base.npz"), ("half", "half.npz"), extra=["--intersect", "--stderr-blocks", "5"])
  md = (tmp_path / "out" / "r.md").read_text()
  assert "the 10 scenarios all runs share (of base 20, half 10)" in md
  assert "(r.png)" in md and (tmp_path / "out" / "r.png").stat().st_size > 0  # the chart
  # The intersection is exactly the baseline restricted to those scenarios.
  data = json.loads((tmp_path / "out" / "r.json").read_text())
  want = run(offsets[:10]).result()["leaderboard"]["minADE"]
  assert data["overall"]["values"]["base"]["leaderboard"]["minADE"] == pytest.approx(want)
  with pytest.raises(SystemExit):
    main(("base", "base.npz"), ("base", "half.npz"))
  assert "given twice" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    main(("base", "base.npz"), ("one", "one.npz"))
  assert "run 'one' has 1 scenario" in capsys.readouterr().err
