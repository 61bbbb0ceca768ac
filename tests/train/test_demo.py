"""The one-command demo at tiny sizes: cached data and answers, two runs, the labelled report."""

import glob
import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

from configs import womd_wayformer
from pnf_jax.train import demo
from pnf_jax.train import logs
from pnf_jax.train import processes
from pnf_jax.train import sidecars
from pnf_jax.metrics import womd
from pnf_jax.mllm import parse

REPO = pathlib.Path(__file__).resolve().parents[2]
METRICS = ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP")


def test_demo_writes_the_labelled_comparison(tiny_demo_dir, tmp_path, capsys, monkeypatch,
                                             compilation_cache_env):
  # The children of the side-by-side runs get this session's devices and compilation cache.
  for k, v in compilation_cache_env.items():
    monkeypatch.setenv(k, v)
  config = womd_wayformer.get_config("demo,tiny")
  config.demo.data_dir = tiny_demo_dir  # generated and annotated already: both are cached
  config.demo.side_by_side_min_available_gb = 0.0  # whatever memory the test machine has
  config.demo.pictures = 0  # drawn by the in-turn run below (the notebook), as the same call
  assert config.demo.side_by_side and processes.side_by_side_possible()
  report = demo.run_demo(config, str(tmp_path))
  out = capsys.readouterr().out
  assert "SYNTHETIC DATA" in out and "generating" not in out  # cached dataset reused
  saved = json.load(open(tmp_path / "demo_report.json"))
  assert saved["synthetic"] is True and "SYNTHETIC" in saved["meta"]["label"]
  assert saved["meta"]["side_by_side"] is True
  if saved["meta"]["peak_tree_rss_mb"] is not None:  # Linux: the children's memory is counted
    assert saved["meta"]["peak_tree_rss_mb"] > saved["meta"]["peak_tree_pss_mb"] > 1000
  for run in ("baseline", "pnf"):
    for k in METRICS:
      assert saved[run][k] == pytest.approx(report[run][k])
      assert saved[run][f"{k}_stderr"] >= 0
  assert saved["split"] == "test" and saved["validation"]["split"] == "validation"
  assert saved["meta"]["num_test_scenarios"] == config.demo.num_test_scenarios
  assert saved["meta"]["num_validation_scenarios"] == config.demo.num_validation_scenarios
  assert saved["meta"]["mllm_knowledge"] == "present" and "ORACLE" not in out
  # The test split is read once, by each run's final state; every other evaluation reads
  # the validation split.
  for run in ("baseline", "pnf"):
    evals = os.listdir(tmp_path / run / "eval")
    steps = config.train.num_steps
    assert sorted(n for n in evals if "test" in n) == [f"metrics_test_{steps}.json",
                                                      f"records_test_{steps}.npz"]
    assert len([n for n in evals if n.startswith("records_eval_")]) >= 1
  for k in METRICS:
    c = saved["comparison"][k]
    assert c["delta"] == pytest.approx(saved["pnf"][k] - saved["baseline"][k])
    assert c["paired_stderr"] >= 0
  results = {run: womd.MotionMetricsAccumulator.load(
      logs.records_path(str(tmp_path / run), "test", config.train.num_steps)).result()
      for run in ("baseline", "pnf")}
  vehicle_ade = saved["by_type"]["VEHICLE"]["minADE"]
  assert vehicle_ade["baseline"] == pytest.approx(
      sum(results["baseline"][f"TYPE_VEHICLE_{s}"]["minADE"] for s in (5, 9, 15)) / 3)
  assert vehicle_ade["improvement"] == pytest.approx(vehicle_ade["baseline"] - vehicle_ade["pnf"])
  assert set(saved["by_type"]) == set(demo.TYPES) and vehicle_ade["paired_stderr"] >= 0
  assert "per type" in out and "VEHICLE" in out
  assert not json.load(open(tmp_path / "baseline" / "config.json"))["model"]["pnf"]["enabled"]
  pnf_config = json.load(open(tmp_path / "pnf" / "config.json"))
  assert pnf_config["model"]["pnf"]["enabled"] and pnf_config["data"]["sidecar_dir"]
  markdown = open(tmp_path / "demo_report.md").read()
  assert "SYNTHETIC" in markdown and "(demo_comparison.png)" in markdown
  assert (tmp_path / "demo_comparison.png").stat().st_size > 0 and saved["scenes"] == []

  # In turn, in one process: notebooks/01_quickstart.ipynb at the tiny sizes on the same
  # data gives the same report; notebooks/03_results.ipynb then reads the side-by-side runs.
  env = {**compilation_cache_env, "PNF_NOTEBOOK_SMALL": "1",
         "PNF_NOTEBOOK_DATA_DIR": tiny_demo_dir, "PNF_NOTEBOOK_WORKDIR": str(tmp_path / "in_turn")}
  cells = _execute_notebook("01_quickstart.ipynb", env)
  in_turn = json.load(open(tmp_path / "in_turn" / "demo_report.json"))
  assert in_turn["meta"]["side_by_side"] is False
  for run in ("baseline", "pnf"):
    assert in_turn[run] == saved[run]
  assert _images(cells) >= 4  # the MLLM's view, the chart, two compared scenes
  # The test scenes where +PnF gained most and lost most, drawn baseline | +PnF, in the report.
  scenes, pictures = in_turn["scenes"], 1  # the quickstart's small setting
  changes = [s["minADE_change"] for s in scenes]
  assert len(scenes) == min(2 * pictures, config.demo.num_test_scenarios)
  assert changes[:pictures] == sorted(changes[:pictures]) and min(changes) == changes[0]
  markdown = open(tmp_path / "in_turn" / "demo_report.md").read()
  for s in scenes:
    assert os.path.exists(s["picture"])
    assert os.path.relpath(s["picture"], tmp_path / "in_turn") in markdown
  cells = _execute_notebook("03_results.ipynb", {**env, "PNF_NOTEBOOK_RUNS": str(tmp_path)})
  shown = "".join(_texts(cells))
  assert "2 runs, split: test" in shown and "Hardest" in shown and _images(cells) >= 3
  # Then the repository's synthetic paper suite (docs/results/paper_results.json): its tables
  # and its three figures.
  assert "The PnF gain against plain addition" in shown and _images(cells) >= 6


def _execute_notebook(name: str, env: dict[str, str]) -> list:
  """Runs notebooks/<name> in a fresh kernel (working folder notebooks/, `env` added); its
  cells with their outputs. A failing cell fails the test with the cell's error."""
  import nbclient  # pylint: disable=g-import-not-at-top
  import nbformat  # pylint: disable=g-import-not-at-top
  folder = REPO / "notebooks"
  book = nbformat.read(folder / name, as_version=4)
  keys = ("GOOGLE_API_KEY", "GEMINI_API_KEY", "OPENAI_API_KEY")  # never a real call from CI
  kernel_env = {k: v for k, v in {**os.environ, **env}.items() if k not in keys}
  client = nbclient.NotebookClient(book, timeout=600, kernel_name="python3",
                                   resources={"metadata": {"path": str(folder)}})
  client.execute(env=kernel_env)
  return book.cells


def _outputs(cells) -> list:
  return [o for c in cells if c.cell_type == "code" for o in c.outputs]


def _images(cells) -> int:
  return sum("image/png" in o.get("data", {}) for o in _outputs(cells))


def _texts(cells) -> list[str]:
  return [o.get("text", "") + o.get("data", {}).get("text/markdown", "")
          for o in _outputs(cells)]


def test_the_mllm_notebook_renders_requests_and_skips_calls_without_a_key(tiny_demo_dir,
                                                                          tmp_path):
  cells = _execute_notebook("02_real_mllm.ipynb", {
      "PNF_NOTEBOOK_SMALL": "1", "PNF_NOTEBOOK_DATA_DIR": tiny_demo_dir,
      "PNF_NOTEBOOK_WORKDIR": str(tmp_path), "JAX_PLATFORMS": "cpu"})
  shown = "".join(_texts(cells))
  assert "No API key found" in shown and "skipped: no API key" in shown
  assert "requests in the shard" in shown and _images(cells) >= 1


def test_run_config_keeps_the_pnf_options_and_switches_only_pnf():
  config = womd_wayformer.get_config("demo,gain=constant,no_scene")
  base = demo.run_config(config, "tr*", "va*", "side", pnf=False)
  pnf = demo.run_config(config, "tr*", "va*", "side", pnf=True)
  assert (base.model.pnf.enabled, pnf.model.pnf.enabled) == (False, True)
  assert pnf.model.pnf.gain == "constant" and "scene" not in pnf.model.pnf.groups
  assert (base.data.sidecar_dir, pnf.data.sidecar_dir) == ("", "side")
  base.model.pnf.enabled = True
  base.data.sidecar_dir = "side"
  assert base.to_dict() == pnf.to_dict()  # same data, seed, steps and model otherwise
  assert pnf.train.num_steps == config.train.num_steps
  # Both runs keep their (identical) fit with the dataset, so the second one reuses it.
  fits = [demo.run_config(config, "/cache/data/tr*", "/cache/data/va*", "side", pnf)
          .model.decoder.intention_points_cache_dir for pnf in (False, True)]
  assert fits == ["/cache/data", "/cache/data"]
  config.model.decoder.intention_points_cache_dir = "/mine"
  assert demo.run_config(config, "/cache/data/tr*", "va*", "", False
                         ).model.decoder.intention_points_cache_dir == "/mine"
  # The generated records' roadgraph size follows the generator, also when overridden late.
  config.demo.synthetic.num_roadgraph_samples = 30000
  assert demo.run_config(config, "tr*", "va*", "", False).data.num_roadgraph_samples == 30000


def test_the_demo_runs_share_a_compilation_cache_unless_told_otherwise(monkeypatch, tmp_path):
  monkeypatch.setenv("PNF_JAX_CACHE", str(tmp_path))
  config = womd_wayformer.get_config("demo")
  runs = [demo.run_config(config, "tr*", "va*", "side", pnf=p) for p in (False, True)]
  assert {r.train.compilation_cache_dir for r in runs} == {str(tmp_path / "jax_compilation")}
  def cache_dir():
    return demo.run_config(config, "tr*", "va*", "", False).train.compilation_cache_dir
  config.train.compilation_cache_dir = "/elsewhere"
  assert cache_dir() == "/elsewhere"
  config.train.compilation_cache_dir = ""
  config.demo.compilation_cache = False
  assert cache_dir() == ""


def test_the_demo_variant_sets_the_demo_sizes_over_the_paper_config():
  paper, small = womd_wayformer.get_config(""), womd_wayformer.get_config("demo")
  assert paper.model.pnf.gain == "learned"  # the product's default stays the paper's
  assert small.model.pnf.gain == "learned"  # the demo's too (chosen on validation)
  assert womd_wayformer.get_config("demo,gain=none").model.pnf.gain == "none"
  assert (paper.model.encoder.roadgraph_tokens, small.model.encoder.roadgraph_tokens) == (
      "points", "polylines")
  assert (paper.model.decoder.intention_points, small.model.decoder.intention_points) == (
      "none", "kmeans")
  assert (paper.model.aggregation.method, small.model.aggregation.method) == ("nms", "multipath")
  assert small.data.cache_examples and not paper.data.cache_examples
  assert small.train.num_steps < paper.train.num_steps and small.model.d_model < paper.model.d_model
  # Only sizes and choices: the loss, the prior and every training rule are the paper config's.
  assert small.model.loss.to_dict() == paper.model.loss.to_dict()
  assert small.model.decoder.trajectory_prior == paper.model.decoder.trajectory_prior
  assert small.demo.to_dict() == paper.demo.to_dict()


def test_main_without_data_runs_the_demo_variant_with_the_overrides(tmp_path):
  code = ("import json, sys; from absl import flags; from pnf_jax import main; "
          "flags.FLAGS(sys.argv); print(json.dumps(main.demo_config().to_dict(), default=str))")
  args = ["--config=configs/womd_wayformer.py:gain=constant", f"--workdir={tmp_path}",
          "--config.train.num_steps=7", "--config.demo.seed=3", "--config.data.batch_size=24"]
  out = subprocess.run([sys.executable, "-c", code, *args], check=True, capture_output=True,
                       text=True, cwd=REPO).stdout
  config = json.loads(out.strip().splitlines()[-1])
  want = womd_wayformer.get_config("gain=constant,demo")
  assert config["data"]["num_targets"] == want.data.num_targets  # the demo's sizes
  assert config["model"]["encoder"]["roadgraph_tokens"] == "polylines"
  assert config["model"]["pnf"]["gain"] == "constant"  # the file's variant
  assert (config["train"]["num_steps"], config["demo"]["seed"], config["data"]["batch_size"]) == (
      7, 3, 24)  # and the command line's overrides, over the demo's


def test_finished_sidecars_are_not_annotated_again(tiny_demo, tmp_path, monkeypatch):
  from pnf_jax.mllm import annotate as annotate_lib  # pylint: disable=g-import-not-at-top
  data_dir, sidecar_dir = tiny_demo
  copy = shutil.copytree(data_dir, tmp_path / "data")  # the session's dataset stays untouched
  config = womd_wayformer.get_config("demo,tiny")
  config.demo.data_dir = str(copy)
  splits = demo.ensure_dataset(config)
  train_glob = splits.train
  calls = []
  annotate = annotate_lib.annotate
  monkeypatch.setattr(annotate_lib, "annotate",
                      lambda *a, **k: calls.append(a) or annotate(*a, **k))
  copied_sidecars = str(copy / os.path.basename(sidecar_dir))
  assert sidecars.ensure_sidecars(config, splits) == copied_sidecars
  assert not calls  # marked COMPLETE by the fixture's annotation: nothing ran
  monkeypatch.setattr(parse, "PARSER_VERSION", "pnf-parse-test")  # the answers need re-parsing
  assert sidecars.ensure_sidecars(config, splits) == copied_sidecars
  assert len(calls) == 1
  assert sidecars.ensure_sidecars(config, splits) == copied_sidecars
  assert len(calls) == 1  # marked again
  os.remove(os.path.join(copied_sidecars, "COMPLETE"))  # e.g. a killed annotation
  sidecars.ensure_sidecars(config, splits)
  assert len(calls) == 2
  shard = sorted(glob.glob(train_glob))[0]
  os.utime(shard, ns=(os.stat(shard).st_atime_ns, os.stat(shard).st_mtime_ns + 10**9))
  sidecars.ensure_sidecars(config, splits)  # a shard written again
  assert len(calls) == 3


def test_dataset_cache_key_follows_the_generator_settings():
  a = womd_wayformer.get_config()
  b = womd_wayformer.get_config()
  b.demo.synthetic.cyclist_probability = 0.9
  assert demo.dataset_dir(a) != demo.dataset_dir(b)
  assert demo.dataset_dir(a) == demo.dataset_dir(womd_wayformer.get_config())
  a.demo.data_dir = "/x"
  assert demo.dataset_dir(a) == "/x"


def test_demo_annotation_renders_images_when_asked(tiny_demo, tmp_path):
  """--config.mllm.images=bev runs the real image path offline: every request carries its
  rendering (other cache keys, another sidecar folder), and the simulated answers, which read
  no pixels, are the same as without images."""
  from pnf_jax.data import files, sidecar  # pylint: disable=g-import-not-at-top
  from pnf_jax.mllm import manifest, vocab  # pylint: disable=g-import-not-at-top
  data_dir, sidecar_dir = tiny_demo
  copy = shutil.copytree(data_dir, tmp_path / "data", ignore=shutil.ignore_patterns("mllm_*"))
  config = womd_wayformer.get_config("demo,tiny")
  config.demo.data_dir = str(copy)
  config.mllm.images = "bev"
  config.mllm.simulated.request_log = str(tmp_path / "requests.jsonl")
  splits = demo.ensure_dataset(config)
  with_images = sidecars.ensure_sidecars(config, splits)
  with open(tmp_path / "requests.jsonl", encoding="utf-8") as f:
    logged = [json.loads(line) for line in f]
  assert logged and all(r["images"] == 1 for r in logged)
  assert os.path.basename(with_images) != os.path.basename(sidecar_dir)
  m = manifest.read_manifest(with_images)
  assert m["images"] == "bev" and m["bev"]["size_px"] == 512
  for shard in files.list_shards(splits.train):
    name = os.path.basename(sidecar.sidecar_path(shard, with_images))
    a = sidecar.read_shard(os.path.join(with_images, name), *vocab.MULTIHOT_DIMS)
    b = sidecar.read_shard(os.path.join(sidecar_dir, name), *vocab.MULTIHOT_DIMS)
    assert a[0] == b[0] and (a[1] == b[1]).all() and (a[2] == b[2]).all()
