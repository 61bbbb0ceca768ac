"""--future_seed: the same present, another future, and the same MLLM answers."""

import glob
import pathlib
import runpy

import numpy as np
import pytest

from pnf_jax.data import sidecar, womd_spec
from pnf_jax.data.synthetic import config, writer
from pnf_jax.mllm import annotate, manifest
from pnf_jax.mllm import config as mllm_config
from tests.data.synthetic.conftest import read_examples

NUM = 10
TOOL = pathlib.Path(__file__).resolve().parents[3] / "tools" / "make_synthetic_womd.py"


@pytest.fixture(scope="module")
def futures(tmp_path_factory):
  """{future seed: (shard paths, examples)} of one dataset seed, each in its own folder."""
  out = {}
  folder = tmp_path_factory.mktemp("future1")  # through the command line
  assert runpy.run_path(str(TOOL))["main"](
      ["--out", str(folder), "--num_scenarios", str(NUM), "--seed", "5", "--split", "train",
       "--workers", "1", "--future_seed", "1"]) == 0
  paths = sorted(p for p in glob.glob(str(folder / "train.tfrecord-*"))
                 if not p.endswith(".jsonl"))
  out[1] = (paths, read_examples(paths))
  cfg = config.get_synthetic_config()
  cfg.future_seed = 2
  folder = tmp_path_factory.mktemp("future2")
  paths = writer.write_dataset(str(folder), "train", NUM, 1, seed=5, cfg=cfg, num_workers=1)
  out[2] = (paths, read_examples(paths))
  return out


def _history_keys():
  return [k for k in womd_spec.parsing_spec()
          if not k.startswith("state/future/") and k not in ("state/difficulty_level",
                                                             "state/objects_of_interest")]


def test_histories_are_equal_and_futures_differ(futures):
  (_, first), (_, second) = futures[1], futures[2]
  rerolled = moved = 0
  for (f1, h1), (f2, h2) in zip(first, second):
    for key in _history_keys():
      np.testing.assert_array_equal(f1[key], f2[key], err_msg=key)
    assert h1["agents"] == h2["agents"] and h1["scene"] == h2["scene"]
    rerolled += h1["future_rerolled"] and h2["future_rerolled"]
    both = (f1["state/future/valid"] == 1) & (f2["state/future/valid"] == 1)
    gap = np.hypot(f1["state/future/x"] - f2["state/future/x"],
                   f1["state/future/y"] - f2["state/future/y"])
    moved += bool((np.where(both, gap, 0.0) > 0.5).any())
  assert rerolled >= NUM - 1 and moved >= NUM // 2


@pytest.mark.parametrize("knowledge", ["present", "future_oracle"])
def test_the_simulated_mllm_sidecars_are_byte_identical_only_if_it_sees_the_present(
    futures, tmp_path, knowledge):
  c = mllm_config.get_mllm_config()
  c.progress = False
  c.simulated.knowledge = knowledge
  made = []
  for future_seed, (paths, _) in futures.items():
    out = str(tmp_path / f"sidecars{future_seed}")
    assert annotate.annotate(paths, out, c).finished
    made.append([open(sidecar.sidecar_path(p, out), "rb").read() for p in paths])
    assert ("ORACLE" in manifest.read_manifest(out)["label"]) == (knowledge == "future_oracle")
  if knowledge == "present":
    assert made[0] == made[1]
  else:  # the test can fail: answers that read the future do differ
    assert made[0] != made[1]
