"""The womd_pnf TFDS dataset: `tfds build` on Beam's DirectRunner with 2 worker processes gives
the raw pipeline's scenarios, and runs read its splits (`tfds:<split>` with `data.tfds_dir`)."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from configs import womd_wayformer
from pnf_jax.data import batch as batch_lib
from pnf_jax.data import pipeline
from pnf_jax.data.tfds import womd_pnf
from pnf_jax.mllm import vocab
from pnf_jax.train import train

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TRAINING_FIELDS = [n for n in batch_lib.FIELD_NAMES
                   if not n.startswith(batch_lib.EVAL_ONLY_PART + "/")]


def test_the_builders_layouts_are_the_configs():
  for layout, variant in (("womd", ""), ("demo", "demo"), ("tiny", "demo,tiny")):
    d = womd_wayformer.get_config(variant).data
    assert womd_pnf.LAYOUTS[layout] == {k: d[k] for k in womd_pnf.LAYOUTS[layout]}, layout
  assert womd_pnf.MLLM_WIDTHS == (vocab.AGENT_MULTIHOT_DIM, vocab.SCENE_MULTIHOT_DIM)


@pytest.fixture(scope="module")
def built(tiny_demo, tmp_path_factory):
  """(version folder, data dir, sidecar dir): the tiny demo's shards built by `tfds build`."""
  if shutil.which("tfds") is None:
    pytest.skip("the tfds command is not installed (pip install -e '.[tfds]')")
  pytest.importorskip("apache_beam")
  data_dir, sidecar_dir = tiny_demo
  out = tmp_path_factory.mktemp("tfds")
  config = {"name": "tiny_mllm_test", "layout": "tiny", "mllm": True, "files": "synthetic",
            "sidecar_dir": sidecar_dir}
  result = subprocess.run(
      ["tfds", "build", "womd_pnf", "--imports=pnf_jax.data.tfds.womd_pnf",
       f"--config={json.dumps(config)}", f"--manual_dir={data_dir}", f"--data_dir={out}",
       "--beam_pipeline_options=direct_num_workers=2,direct_running_mode=multi_processing"],
      cwd=REPO, capture_output=True, text=True, timeout=600,
      env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", "JAX_PLATFORMS": "cpu"})
  assert result.returncode == 0, result.stderr[-3000:]
  return str(out / "womd_pnf" / "tiny_mllm_test" / "1.1.0"), data_dir, sidecar_dir


def _data_config(**overrides):
  config = womd_wayformer.get_config("demo,tiny")
  config.data.update(overrides)
  return config.data


def _raw_scenarios(files, sidecar_dir, training_fields_only):
  """The raw pipeline's one pass over `files` in order, as per-field arrays of real rows."""
  data = _data_config()
  layout = pipeline.layout_from_config(data, vocab.multihot_dims(True))
  fields = {}
  for batch in pipeline.iterate_batches(files, data, layout, training=False, seed=0,
                                        sidecar_dir=sidecar_dir):
    flat = batch_lib.flatten(batch)
    real = flat["scenario_id"].any(axis=-1)
    for name in (TRAINING_FIELDS if training_fields_only else batch_lib.FIELD_NAMES):
      fields.setdefault(name, []).append(flat[name][real])
  return {k: np.concatenate(v) for k, v in fields.items()}


def _tfds_scenarios(version_dir, split):
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  ds = tfds.builder_from_directory(version_dir).as_dataset(split=split, shuffle_files=False)
  rows = list(tfds.as_numpy(ds))
  flat = {}
  for row in rows:
    for part, value in row.items():
      for field, v in (value.items() if isinstance(value, dict) else [("", value)]):
        flat.setdefault(f"{part}/{field}" if field else part, []).append(v)
  return {k: np.stack(v) for k, v in flat.items()}


def _by_scenario(fields):
  """The rows sorted by scenario id (the raw pass interleaves its shards; TFDS keeps shard
  then record order)."""
  order = np.argsort([bytes(x) for x in fields["scenario_id"]], kind="stable")
  return {k: v[order] for k, v in fields.items()}


def test_tfds_build_on_beam_holds_the_raw_pipelines_scenarios(built):
  version_dir, data_dir, sidecar_dir = built
  for split, files, training_only in (
      ("train", os.path.join(data_dir, "train.tfrecord-*"), True),
      ("validation", os.path.join(data_dir, "validation.tfrecord-*"), False)):
    raw = _by_scenario(_raw_scenarios(files, sidecar_dir, training_only))
    stored = _by_scenario(_tfds_scenarios(version_dir, split))
    assert len(stored["scenario_valid"]) == len(raw["scenario_valid"]) > 0, split
    for name, value in raw.items():
      np.testing.assert_array_equal(stored[name], value, err_msg=f"{split}: {name}")
    if split == "train":  # training fields only: the tracks of no agent
      assert stored["tracks/trajectory"].shape[1] == 0
    assert stored["mllm/agent_multihot"].any()  # the sidecars' answers are in


def test_runs_read_its_splits_shuffled_resumable_and_as_the_raw_shards(built, tmp_path,
                                                                      compilation_cache_env):
  version_dir, data_dir, sidecar_dir = built
  data = _data_config(tfds_dir=version_dir)
  layout = pipeline.layout_from_config(data, vocab.multihot_dims(True))

  def stream(start, count):
    batches = pipeline.iterate_batches("tfds:train", data, layout, training=True, seed=0,
                                       start_batch=start)
    return [batch_lib.flatten(next(batches)) for _ in range(count)]

  full, resumed = stream(0, 5), stream(3, 2)
  for a, b in zip(full[3:], resumed):
    for name in TRAINING_FIELDS:
      np.testing.assert_array_equal(a[name], b[name], err_msg=name)
  # An epoch (2 batches of 8) holds each of the 16 training scenarios once, shuffled.
  epoch = np.concatenate([b["scenario_id"] for b in full[:2]])
  raw = _raw_scenarios(os.path.join(data_dir, "train.tfrecord-*"), sidecar_dir, True)
  assert sorted(map(bytes, epoch)) == sorted(map(bytes, raw["scenario_id"]))
  assert [bytes(x) for x in epoch] != [bytes(x) for x in raw["scenario_id"]]
  with pytest.raises(ValueError, match="built for another layout"):
    next(pipeline.iterate_batches("tfds:train", _data_config(tfds_dir=version_dir, num_agents=4),
                                  pipeline.layout_from_config(_data_config(num_agents=4),
                                                              vocab.multihot_dims(True)),
                                  training=True, seed=0))

  # A +PnF run trains on its train split; its checkpoint evaluated on the TFDS validation
  # split and on the raw validation shards gives the same metrics.
  del compilation_cache_env  # the tiny programs other tests compile
  config = womd_wayformer.get_config("tiny")
  config.data.tfds_dir, config.data.train_files = version_dir, "tfds:train"
  config.data.eval_files = os.path.join(data_dir, "validation.tfrecord-*")
  config.data.sidecar_dir = sidecar_dir
  config.train.num_steps = config.train.eval_every_steps = 2
  run_dir = str(tmp_path / "run")
  metrics = train.train_and_evaluate(config, run_dir)
  assert np.isfinite(metrics["minADE"]) and metrics["num_scenarios"] > 0
  config.eval.checkpoint = "latest"
  config.data.eval_files, config.data.sidecar_dir = "tfds:validation", ""
  from_tfds = train.evaluate(config, run_dir)
  for key in ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "num_scenarios"):
    assert from_tfds[key] == pytest.approx(metrics[key], rel=1e-6, abs=1e-9), key
  config.data.tfds_dir = ""
  with pytest.raises(ValueError, match="tfds_dir is empty"):
    train.check_inputs(config, str(tmp_path / "no_dataset"))
