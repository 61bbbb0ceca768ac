"""`python -m pnf_jax.experiments`: the suites' rows, the smoke suite end to end on the tiny
demo data (every table and figure, skipped and resumed runs), and real-data planning."""

from __future__ import annotations

import json
import os

import pytest

from pnf_jax.experiments import results as results_lib
from pnf_jax.experiments import run, runner, suites
from pnf_jax.metrics import womd
from pnf_jax.mllm import vocab
from pnf_jax.train import logs

CONFIG = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "womd_wayformer.py")


def test_the_paper_suite_has_every_row_once_and_tables_name_only_its_rows():
  suite = suites.get_suite("paper", base_accuracy=0.85)
  keys = [r.key for r in suite.rows]
  assert len(keys) == len(set(keys))
  assert {"wayformer_baseline", "wayformer_pnf", "motionlm_baseline", "motionlm_pnf",
          "gain_none", "gain_constant", "delay_1", "delay_2", "oracle", "reference"} <= set(keys)
  assert {f"only_{g}" for g in vocab.GROUPS} | {f"no_{g}" for g in vocab.GROUPS} <= set(keys)
  for table in suite.tables:
    assert set(table.rows) | {table.baseline} <= set(keys)
  main = next(t for t in suite.tables if t.key == "main")
  assert main.baseline_of("motionlm_pnf") == "motionlm_baseline"
  quality = next(t for t in suite.tables if t.key == "quality")
  # The config's own accuracy is the +PnF run, not trained twice.
  assert dict(zip(quality.rows, quality.x))["wayformer_pnf"] == 0.85
  assert "accuracy_0.85" not in keys and quality.x[-1] == "ORACLE"
  assert suite.row("reference").seed == suites.REFERENCE_SEED
  with pytest.raises(ValueError, match="suite"):
    suites.get_suite("full")


def test_real_data_plans_leave_out_simulated_rows_and_need_each_delays_sidecars(tmp_path,
                                                                                dataset):
  train_glob, eval_glob, _ = dataset
  experiment = runner.Experiment(CONFIG, overrides={
      "data.train_files": train_glob, "data.eval_files": eval_glob,
      "mllm.backend": "gemini"}, sidecar_root=str(tmp_path / "sidecars"))
  suite = suites.get_suite("smoke", ("wayformer",))
  with pytest.raises(FileNotFoundError, match="time_offset_s=0"):
    runner.plan(experiment, suite, [0], str(tmp_path / "w"))
  for k in (0, 2):
    os.makedirs(tmp_path / "sidecars" / f"k{k}")
  runs, notes = runner.plan(experiment, suite, [0, 1], str(tmp_path / "w"))
  keys = {r.row.key for r in runs}
  assert "oracle" not in keys and not any(k.startswith("accuracy") for k in keys)
  assert any("oracle" in n for n in notes)
  delayed = [r for r in runs if r.row.key == "delay_2"]
  assert [r.config.data.sidecar_dir for r in delayed] == [str(tmp_path / "sidecars" / "k2")] * 2
  assert {r.config.train.seed for r in delayed} == {0, 1}
  reference = [r for r in runs if r.row.key == "reference"]
  assert len(reference) == 1 and not reference[0].config.model.pnf.enabled
  assert runner.records_tag(reference[0].config) == "eval"  # no test split: validation
  with pytest.raises(ValueError, match="set by the suite"):
    runner.plan(runner.Experiment(CONFIG, variant="baseline"), suite, [0], str(tmp_path))
  nuscenes = CONFIG.replace("womd_wayformer", "nuscenes_wayformer")
  with pytest.raises(ValueError, match="nuScenes"):
    runner.plan(runner.Experiment(nuscenes), suite, [0], str(tmp_path))


def test_the_smoke_suite_writes_every_table_and_figure_and_skips_finished_runs(
    tiny_demo_dir, tmp_path, capsys, compilation_cache_env):
  del compilation_cache_env  # on for this process: the rows share most of their programs
  experiment = runner.Experiment(CONFIG, overrides={"demo.data_dir": tiny_demo_dir,
                                                    "logging.progress_bar": False})
  docs = tmp_path / "docs" / "results.md"
  out = run.run_suite(experiment, "smoke", [0], ("wayformer",), str(tmp_path / "suite"),
                      parallel=0, docs_out=str(docs))
  suite_dir = tmp_path / "suite"
  suite = suites.get_suite("smoke", ("wayformer",))
  assert out["missing"] == []
  for row in suite.rows:
    seed = row.seed if row.seed is not None else 0
    assert (suite_dir / "runs" / row.key / f"seed_{seed}" / "config.json").exists()
  saved = json.load(open(suite_dir / "paper_results.json"))
  assert set(saved["tables"]) == {"main", "gain", "gain_vs_none", "groups", "latency",
                                  "quality"}
  assert saved["meta"]["split"] == "test" and "SYNTHETIC" in saved["meta"]["dataset"]
  # Every number comes from the runs' own test records.
  records = {key: womd.MotionMetricsAccumulator.load(logs.records_file(
      str(suite_dir / "runs" / key / "seed_0"), "test", 6)) for key in ("wayformer_baseline",
                                                                      "wayformer_pnf")}
  pnf = next(e for e in saved["tables"]["main"]["rows"] if e["row"] == "wayformer_pnf")
  base_ade = records["wayformer_baseline"].result()["leaderboard"]["minADE"]
  pnf_ade = records["wayformer_pnf"].result()["leaderboard"]["minADE"]
  assert pnf["per_seed"]["0"]["metrics"]["minADE"] == pytest.approx(pnf_ade)
  assert pnf["per_seed"]["0"]["lead"]["minADE"] == pytest.approx(base_ade - pnf_ade)
  assert pnf["per_seed"]["0"]["paired_stderr"]["minADE"] >= 0
  hard = saved["hardest"]
  assert hard["reference"] == f"reference/seed_{suites.REFERENCE_SEED}"
  assert hard["num_scenarios"] >= 2 and {e["row"] for e in hard["rows"]} == {
      "wayformer_baseline", "wayformer_pnf"}
  # The gain rows' gates, measured at their kept checkpoint (the smoke runs save only the last).
  gates = {(e["row"], e["step"]): e for e in saved["gates"]}
  assert set(gates) == {(r, s) for r in ("gain_none", "wayformer_pnf") for s in (6,)}
  assert gates[("gain_none", 6)]["agent_gate"]["mean"] == 1.0
  assert 0 < gates[("wayformer_pnf", 6)]["agent_gate"]["mean"] < 1
  # And over training, as the runs logged it (every 2 steps of the tiny runs).
  curves = {e["row"]: e["per_seed"]["0"] for e in saved["gate_curves"]}
  assert set(curves) == {"gain_none", "wayformer_pnf"}
  assert curves["wayformer_pnf"]["steps"] == [2, 4, 6] and curves["gain_none"]["agent_gate"] == [
      1.0, 1.0, 1.0]
  quality = saved["tables"]["quality"]["rows"]
  assert [e["x"] for e in quality if not e["is_baseline"]] == [0.85, "ORACLE"]
  markdown = (suite_dir / "paper_tables.md").read_text()
  for title in ("Table 1", "The PnF gain", "Reasoning groups", "Latency", "answer quality",
                "Hardest", "How far the gates open"):
    assert title in markdown
  for name in ("latency", "quality", "ablations", "gates"):
    assert (suite_dir / "figures" / f"{name}.png").stat().st_size > 0
    assert (docs.parent / "results" / f"{name}.png").exists()
    assert f"(results/{name}.png)" in docs.read_text()
  assert "commit" in docs.read_text().splitlines()[2]
  assert _same(results_lib.read(str(docs.parent / "results" / "paper_results.json"))["tables"],
               out["tables"])  # every number beside the docs, read back as built

  # Again: nothing to train, the same tables (a killed run resumes through the training
  # loop's own resume, tests/train/test_train.py).
  capsys.readouterr()
  again = run.run_suite(experiment, "smoke", [0], ("wayformer",), str(suite_dir), parallel=0)
  assert "7 of 7 runs finished already" in capsys.readouterr().out
  assert _same(again["tables"], out["tables"])
  # The dry run lists every run with its state (its step timing is the benchmark's concern).
  os.remove(logs.records_file(str(suite_dir / "runs" / "oracle" / "seed_0"), "test", 6))
  run.run_suite(experiment, "smoke", [0], ("wayformer",), str(suite_dir), parallel=0,
                dry_run=True, step_seconds=lambda r: 0.5)
  listing = capsys.readouterr().out
  assert listing.count(" finished ") == 6 and "resumes at step 6" in listing
  assert "about 0.0 min of one run's time" in listing
  partial = run.run_suite(experiment, "smoke", [0], ("wayformer",), str(suite_dir),
                          parallel=0, tables_only=True)  # nothing trained: oracle missing
  assert partial["missing"] == ["oracle/seed_0"]
  assert "Runs not finished (left out above): oracle/seed_0" in (
      suite_dir / "paper_tables.md").read_text()


def test_a_second_suite_command_on_a_training_folder_stops_at_once(tiny_demo_dir, tmp_path):
  from pnf_jax import file_lock  # pylint: disable=g-import-not-at-top
  experiment = runner.Experiment(CONFIG, overrides={"demo.data_dir": tiny_demo_dir})
  with file_lock.exclusive(str(tmp_path / ".training.lock")):  # the first command's
    with pytest.raises(file_lock.LockHeld, match="another suite command is training"):
      run.run_suite(experiment, "smoke", [0], ("wayformer",), str(tmp_path), parallel=0)
  assert not (tmp_path / "runs").exists()  # nothing trained


def _same(a, b) -> bool:
  """Equal as the JSON writes them (NaN, the sd of one seed, as null)."""
  return results_lib.to_json(a) == results_lib.to_json(b)


def test_a_row_summary_has_the_mean_and_sd_over_seeds():
  from tests.eval.test_reports import run as make_run  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  offsets = np.linspace(0.1, 3.0, 12)
  records = {("b", 0): make_run(offsets), ("b", 1): make_run(offsets),
             ("p", 0): make_run(offsets * 0.9), ("p", 1): make_run(offsets * 0.8)}
  row = suites.Row("p", "p")
  entry = results_lib.row_summary(row, "b", [0, 1], records)
  leads = [entry["per_seed"][s]["lead"]["minADE"] for s in ("0", "1")]
  assert leads[1] > leads[0] > 0
  assert entry["lead"]["mean"]["minADE"] == pytest.approx(np.mean(leads))
  assert entry["lead"]["sd"]["minADE"] == pytest.approx(np.std(leads, ddof=1))
  assert results_lib.row_summary(row, "b", [0, 1, 2], records)["seeds"] == [0, 1]
