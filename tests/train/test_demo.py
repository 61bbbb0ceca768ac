"""The one-command demo at tiny sizes: cached data and answers, two runs, the labelled report."""

import glob
import json
import os
import shutil

import pytest

from configs import womd_wayformer
from pnf_jax.train import demo
from pnf_jax.train import logs
from pnf_jax.train import processes
from pnf_jax.metrics import womd
from pnf_jax.mllm import parse

METRICS = ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP")


def test_demo_writes_the_labelled_comparison(tiny_demo_dir, tmp_path, capsys, monkeypatch,
                                             compilation_cache_env):
  # The children of the side-by-side runs get this session's devices and compilation cache.
  for k, v in compilation_cache_env.items():
    monkeypatch.setenv(k, v)
  config = womd_wayformer.get_config("tiny")
  config.demo.data_dir = tiny_demo_dir  # generated and annotated already: both are cached
  config.demo.side_by_side_min_available_gb = 0.0  # whatever memory the test machine has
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
  assert saved["meta"]["num_eval_scenarios"] == config.demo.num_eval_scenarios
  for k in METRICS:
    c = saved["comparison"][k]
    assert c["delta"] == pytest.approx(saved["pnf"][k] - saved["baseline"][k])
    assert c["paired_stderr"] >= 0
  results = {run: womd.MotionMetricsAccumulator.load(
      logs.records_path(str(tmp_path / run), "eval", config.demo.num_steps)).result()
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
  assert "SYNTHETIC" in open(tmp_path / "demo_report.md").read()

  # In turn, in this process: the same report.
  config.demo.side_by_side = False
  in_turn = demo.run_demo(config, str(tmp_path / "in_turn"))
  assert in_turn["meta"]["side_by_side"] is False
  for run in ("baseline", "pnf"):
    assert in_turn[run] == report[run]


def test_run_config_keeps_the_pnf_options_and_switches_only_pnf():
  config = womd_wayformer.get_config("gain=constant,no_scene")
  base = demo.run_config(config, "tr*", "va*", "side", pnf=False)
  pnf = demo.run_config(config, "tr*", "va*", "side", pnf=True)
  assert (base.model.pnf.enabled, pnf.model.pnf.enabled) == (False, True)
  assert pnf.model.pnf.gain == "constant" and "scene" not in pnf.model.pnf.groups
  assert (base.data.sidecar_dir, pnf.data.sidecar_dir) == ("", "side")
  base.model.pnf.enabled = True
  base.data.sidecar_dir = "side"
  assert base.to_dict() == pnf.to_dict()  # same data, seed, steps and model otherwise
  assert pnf.train.num_steps == config.demo.num_steps


def test_the_demo_runs_share_a_compilation_cache_unless_told_otherwise(monkeypatch, tmp_path):
  monkeypatch.setenv("PNF_JAX_CACHE", str(tmp_path))
  config = womd_wayformer.get_config("")
  runs = [demo.run_config(config, "tr*", "va*", "side", pnf=p) for p in (False, True)]
  assert {r.train.compilation_cache_dir for r in runs} == {str(tmp_path / "jax_compilation")}
  def cache_dir():
    return demo.run_config(config, "tr*", "va*", "", False).train.compilation_cache_dir
  config.train.compilation_cache_dir = "/elsewhere"
  assert cache_dir() == "/elsewhere"
  config.train.compilation_cache_dir = ""
  config.demo.compilation_cache = False
  assert cache_dir() == ""


def test_the_demo_gain_is_plain_addition_unless_a_gain_variant_is_chosen():
  default = womd_wayformer.get_config("")
  assert default.model.pnf.gain == "learned"  # the product's default stays the paper's
  assert demo.run_config(default, "tr*", "va*", "side", pnf=True).model.pnf.gain == "none"
  learned = womd_wayformer.get_config("gain=learned")
  assert demo.run_config(learned, "tr*", "va*", "side", pnf=True).model.pnf.gain == "learned"
  default.demo.pnf_gain = ""
  assert demo.run_config(default, "tr*", "va*", "side", pnf=True).model.pnf.gain == "learned"


def test_run_config_carries_the_loss_aggregation_prior_intention_points_and_tokens_over():
  config = womd_wayformer.get_config("")
  config.model.loss.classification_weight = 3.0
  config.model.aggregation.nms_threshold = 4.0
  config.model.decoder.trajectory_prior = "none"
  config.model.decoder.offset_growth = "linear"
  config.model.decoder.intention_points = "kmeans"
  config.model.loss.mode_assignment = "intention_point"
  c = demo.run_config(config, "tr*", "va*", "side", pnf=True)
  assert c.model.loss.classification_weight == 3.0
  assert c.model.aggregation.nms_threshold == 4.0
  assert c.model.decoder.trajectory_prior == "none"
  assert c.model.decoder.offset_growth == "linear"
  assert c.model.decoder.intention_points == "kmeans"
  assert c.model.loss.mode_assignment == "intention_point"
  assert c.model.d_model == config.demo.d_model  # the sizes are still the demo's
  # demo.intention_points chooses the demo's queries; "" leaves the model's.
  def queries():
    return demo.run_config(config, "tr*", "va*", "", False).model.decoder.intention_points
  config.demo.intention_points = "none"
  assert queries() == "none"
  config.demo.intention_points = ""
  assert queries() == "kmeans"
  assert womd_wayformer.get_config("").demo.intention_points == "kmeans"  # the demo's default
  # demo.<kind>_tokens likewise choose the demo's encoder tokens over the model's.
  for key, wayformer, pooled in (("roadgraph_tokens", "points", "polylines"),
                                 ("agent_tokens", "steps", "agents"),
                                 ("traffic_light_tokens", "steps", "lights")):
    tokens = lambda: demo.run_config(config, "tr*", "va*", "", False).model.encoder[key]  # noqa
    config.model.encoder[key] = pooled
    config.demo[key] = ""
    assert tokens() == pooled, key
    config.demo[key] = wayformer
    assert tokens() == wayformer, key
    assert womd_wayformer.get_config("").model.encoder[key] == wayformer  # Wayformer's
  assert womd_wayformer.get_config("").demo.roadgraph_tokens == "polylines"  # the demo's default
  # demo.aggregation likewise chooses the method and keeps the other aggregation settings.
  config.demo.aggregation = ""
  assert demo.run_config(config, "tr*", "va*", "", False).model.aggregation.method == "nms"
  config.demo.aggregation = "multipath"
  agg = demo.run_config(config, "tr*", "va*", "", False).model.aggregation
  assert agg.method == "multipath" and agg.nms_threshold == 4.0
  assert womd_wayformer.get_config("").demo.aggregation == "multipath"  # the demo's default
  assert womd_wayformer.get_config("").model.aggregation.method == "nms"
  # Both runs keep their (identical) fit with the dataset, so the second one reuses it.
  fits = [demo.run_config(config, "/cache/data/tr*", "/cache/data/va*", "side", pnf)
          .model.decoder.intention_points_cache_dir for pnf in (False, True)]
  assert fits == ["/cache/data", "/cache/data"]
  config.model.decoder.intention_points_cache_dir = "/mine"
  assert demo.run_config(config, "/cache/data/tr*", "va*", "", False
                         ).model.decoder.intention_points_cache_dir == "/mine"


def test_finished_sidecars_are_not_annotated_again(tiny_demo, tmp_path, monkeypatch):
  from pnf_jax.mllm import annotate as annotate_lib  # pylint: disable=g-import-not-at-top
  data_dir, sidecar_dir = tiny_demo
  copy = shutil.copytree(data_dir, tmp_path / "data")  # the session's dataset stays untouched
  config = womd_wayformer.get_config("tiny")
  config.demo.data_dir = str(copy)
  train_glob, eval_glob = demo.ensure_dataset(config)
  calls = []
  annotate = annotate_lib.annotate
  monkeypatch.setattr(annotate_lib, "annotate",
                      lambda *a, **k: calls.append(a) or annotate(*a, **k))
  copied_sidecars = str(copy / os.path.basename(sidecar_dir))
  assert demo.ensure_sidecars(config, train_glob, eval_glob) == copied_sidecars
  assert not calls  # marked COMPLETE by the fixture's annotation: nothing ran
  monkeypatch.setattr(parse, "PARSER_VERSION", "pnf-parse-test")  # the answers need re-parsing
  assert demo.ensure_sidecars(config, train_glob, eval_glob) == copied_sidecars
  assert len(calls) == 1
  assert demo.ensure_sidecars(config, train_glob, eval_glob) == copied_sidecars
  assert len(calls) == 1  # marked again
  os.remove(os.path.join(copied_sidecars, "COMPLETE"))  # e.g. a killed annotation
  demo.ensure_sidecars(config, train_glob, eval_glob)
  assert len(calls) == 2
  shard = sorted(glob.glob(train_glob))[0]
  os.utime(shard, ns=(os.stat(shard).st_atime_ns, os.stat(shard).st_mtime_ns + 10**9))
  demo.ensure_sidecars(config, train_glob, eval_glob)  # a shard written again
  assert len(calls) == 3


def test_dataset_cache_key_follows_the_generator_settings():
  a = womd_wayformer.get_config()
  b = womd_wayformer.get_config()
  b.synthetic.cyclist_probability = 0.9
  assert demo.dataset_dir(a) != demo.dataset_dir(b)
  assert demo.dataset_dir(a) == demo.dataset_dir(womd_wayformer.get_config())
  a.demo.data_dir = "/x"
  assert demo.dataset_dir(a) == "/x"
