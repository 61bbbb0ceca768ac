"""Bad input at every entry point: one line naming the culprit, exit status 2, no traceback,
nothing finished lost; and damaged record bytes never hang the reader or leak a raw
TensorFlow error.

The command cases run as real processes, all at once (each pays its own imports)."""

from __future__ import annotations

import concurrent.futures
import os
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pnf_jax import cli
from pnf_jax.data import pipeline
from pnf_jax.data import records as records_lib
from pnf_jax.data import womd_spec

REPO = os.path.join(os.path.dirname(__file__), "..", "..")
MAIN = [sys.executable, "-m", "pnf_jax.main"]
TINY = "--config=configs/womd_wayformer.py:tiny,baseline"


def _tool(name):
  return [sys.executable, os.path.join(REPO, "tools", name)]


def _prepare(tmp):
  """The files the cases read: a file where a folder belongs, an empty shard, a shard whose
  first record is corrupt, a finished synthetic split, and two runs of other scenarios."""
  from tests.eval.test_reports import run  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  (tmp / "a_file").write_text("not a folder")
  (tmp / "empty.tfrecord").write_bytes(b"")
  made = subprocess.run(_tool("make_synthetic_womd.py") + [
      f"--out={tmp / 'syn2'}", "--num_scenarios=2", "--workers=1"], capture_output=True,
      text=True, timeout=240, check=False, cwd=REPO)
  assert made.returncode == 0, made.stderr[-1000:]
  raw = bytearray((tmp / "syn2" / "train.tfrecord-00000-of-00001").read_bytes())
  raw[5000] ^= 0xFF  # inside record 0's payload: its CRC fails
  (tmp / "corrupt.tfrecord").write_bytes(bytes(raw))
  offsets = np.linspace(0.1, 3.0, 20)
  run(offsets).save(tmp / "all.npz")
  run(offsets[:10]).save(tmp / "half.npz")


def _cases(tmp):
  """(name, argv, exit status, what the message must name, one `error:` line?)."""
  a_file = tmp / "a_file"
  empty = tmp / "empty.tfrecord"
  report = [sys.executable, "-m", "pnf_jax.eval.report", "--baseline", "a", "--dataset", "x",
            "--out", str(tmp / "rep")]
  return [
      ("main: a corrupt first record (#2)", MAIN + [
          TINY, f"--workdir={tmp / 'w5'}", f"--config.data.train_files={tmp / 'corrupt.tfrecord'}",
          f"--config.data.eval_files={tmp / 'corrupt.tfrecord'}"], 2, "record 0", True),
      ("make_synthetic_womd: a folder of other settings (#3)", _tool("make_synthetic_womd.py") + [
          f"--out={tmp / 'syn2'}", "--num_scenarios=3", "--seed=1", "--workers=1"], 2,
       "other settings (differ: num_scenarios, seed", True),
      ("eval.report: runs of other scenarios (#4)", report + [
          "--run", f"a={tmp / 'all.npz'}", "--run", f"b={tmp / 'half.npz'}"], 2,
       "different scenarios", True),
      ("eval.report: a run name given twice (#4)", report + [
          "--run", f"a={tmp / 'all.npz'}", "--run", f"a={tmp / 'half.npz'}"], 2, "given twice",
       True),
      ("inspect: a corrupt record is listed, the summary kept (#5)", [
          sys.executable, "-m", "pnf_jax.data.inspect", str(tmp / "corrupt.tfrecord")], 1,
       "crc", False),
      ("main: --workdir is a file", MAIN + [TINY, f"--workdir={a_file}",
                                            f"--config.data.train_files={empty}"],
       2, "is a file", True),
      ("main: no training files", MAIN + [TINY, f"--workdir={tmp / 'w1'}",
                                          f"--config.data.train_files={tmp}/nope-*"],
       2, "config.data.train_files: no files match", True),
      ("main: a misspelled config key", MAIN + [
          TINY, f"--workdir={tmp / 'w2'}", "--config.train.num_stepz=3"], 2, "num_stepz", True),
      ("main: a config file that is not there", MAIN + [
          "--config=configs/nope.py", f"--workdir={tmp / 'w3'}"], 2, "configs/nope.py", True),
      ("main: an empty training file", MAIN + [
          TINY, f"--workdir={tmp / 'w4'}", f"--config.data.train_files={empty}",
          f"--config.data.eval_files={empty}"], 2, "empty.tfrecord", True),
      ("inspect: a path that is not there", [sys.executable, "-m", "pnf_jax.data.inspect",
                                             str(tmp / "nope.tfrecord")], 2, "nope.tfrecord", True),
      ("make_synthetic_womd: a negative count", _tool("make_synthetic_womd.py") + [
          f"--out={tmp / 'syn'}", "--num_scenarios=-1"], 2, "num_scenarios", True),
      ("annotate: --sidecar_dir is a file", _tool("annotate.py") + [
          f"--input={empty}", f"--sidecar_dir={a_file}"], 2, "is a file", True),
      ("annotate: no input", _tool("annotate.py") + [
          f"--input={tmp}/nope-*", f"--sidecar_dir={tmp / 'side'}"], 2, "no files match", True),
      ("annotate: a bad image kind", _tool("annotate.py") + [
          f"--input={empty}", f"--sidecar_dir={tmp / 'side2'}", "--mllm.images=photos"],
       2, "mllm.images", True),
      ("render: a misspelled flag key", _tool("render.py") + [
          f"--input={empty}", f"--out={tmp / 'r'}", "--mllm.bev.sizepx=3"], 2, "sizepx", True),
      ("preprocess: no input", _tool("preprocess.py") + [
          "--config=configs/womd_wayformer.py:tiny,baseline",
          f"--config.data.train_files={tmp}/nope-*",
          f"--config.data.preprocessed_dir={tmp / 'pre'}"], 2, "no files match", True),
      ("preprocess: PnF without sidecars", _tool("preprocess.py") + [
          "--config=configs/womd_wayformer.py:tiny", f"--config.data.train_files={empty}",
          f"--config.data.preprocessed_dir={tmp / 'pre'}"], 2, "sidecar_dir", True),
      ("main: PnF without sidecars", MAIN + [
          "--config=configs/womd_wayformer.py:tiny", f"--workdir={tmp / 'w6'}",
          f"--config.data.train_files={tmp / 'syn2'}"], 2, "sidecar_dir is empty", True),
      ("main: nuScenes without a tree", MAIN + [
          "--config=configs/nuscenes_wayformer.py:tiny,baseline", f"--workdir={tmp / 'w7'}"],
       2, "needs data.nuscenes_root", True),
      ("experiments: seeds that are not numbers", [
          sys.executable, "-m", "pnf_jax.experiments", f"--workdir={tmp / 'x1'}",
          "--seeds=0,one"], 2, "a list of integers", True),
      ("eval.report: a run file that is not there", [
          sys.executable, "-m", "pnf_jax.eval.report", "--run", f"a={tmp / 'a.npz'}",
          "--run", f"b={tmp / 'b.npz'}", "--baseline", "a", "--dataset", "x",
          "--out", str(tmp / "rep")], 2, "a.npz", True),
  ]


def test_every_entry_point_names_the_culprit_in_one_line(tmp_path):
  _prepare(tmp_path)
  before = sorted(p.name for p in (tmp_path / "syn2").iterdir())
  cases = _cases(tmp_path)
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", PYTHONWARNINGS="ignore")
  env.pop(cli.TRACEBACK_ENV, None)

  def run(case):
    argv = case[1]
    return subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env=env,
                          timeout=240, check=False)

  with concurrent.futures.ThreadPoolExecutor(4) as pool:
    results = list(pool.map(run, cases))
  failures = []
  for (name, _, status, culprit, one_line), r in zip(cases, results):
    errors = [l for l in r.stderr.splitlines() if ": error: " in l]
    named = (len(errors) == 1 and culprit in errors[0]) if one_line else (
        culprit in r.stdout + r.stderr)
    ok = r.returncode == status and "Traceback" not in r.stderr and named
    if not ok:
      failures.append(f"{name}: exit {r.returncode}, stderr tail {r.stderr[-600:]!r}")
  assert not failures, "\n".join(failures)
  assert (tmp_path / "a_file").read_text() == "not a folder"  # nothing overwritten
  assert not any((tmp_path / w).exists() for w in ("w1", "w2", "w3", "w4/config.json", "x1"))
  assert sorted(p.name for p in (tmp_path / "syn2").iterdir()) == before  # kept as it was


def test_internal_errors_keep_their_traceback():
  @cli.user_errors_as_one_line("t")
  def broken():
    import numpy as np  # pylint: disable=g-import-not-at-top
    return np.zeros(3).reshape(2, 2)  # a ValueError from inside a library: a bug

  with pytest.raises(ValueError, match="reshape"):
    broken()

  @cli.user_errors_as_one_line("t")
  def bad_input():
    from pnf_jax.data import files  # pylint: disable=g-import-not-at-top
    return files.list_shards("/no/such/folder/*.tfrecord")  # raised by the project: a user error

  with pytest.raises(SystemExit) as e:
    bad_input()
  assert e.value.code == cli.EXIT_USER_ERROR


@pytest.fixture(scope="module")
def one_record(tmp_path_factory):
  """One synthetic WOMD-format record (the real one needs shared/; the reader is the same)."""
  # pylint: disable=g-import-not-at-top
  from pnf_jax.data.synthetic import config as synthetic_config
  from pnf_jax.data.synthetic import writer
  (path,) = writer.write_dataset(str(tmp_path_factory.mktemp("damage")), "train", 1, 1, 0,
                                 synthetic_config.get_synthetic_config(), num_workers=1)
  with open(path, "rb") as f:
    return f.read()


@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_bytes_never_hang_or_leak_a_raw_tensorflow_error(one_record, tmp_path, data):
  raw = bytearray(one_record)
  how = data.draw(st.sampled_from(["flip", "truncate", "zero_run"]))
  at = data.draw(st.integers(0, len(raw) - 1))
  if how == "flip":
    raw[at] ^= data.draw(st.integers(1, 255))
  elif how == "truncate":
    del raw[at:]
  else:
    raw[at:at + 64] = bytes(min(64, len(raw) - at))
  path = tmp_path / f"damaged-{how}-{at}.tfrecord"
  path.write_bytes(bytes(raw))
  cfg = _data_config()
  layout = pipeline.layout_from_config(cfg)
  try:
    batches = list(pipeline.iterate_batches([str(path)], cfg, layout, training=False, seed=0))
  except (records_lib.CorruptRecordError, womd_spec.SchemaError, ValueError) as e:
    assert path.name in str(e) or "record" in str(e), e
  else:
    assert len(batches) <= 1  # the damage did not touch what is read (or kept one record)


def _data_config():
  import ml_collections  # pylint: disable=g-import-not-at-top
  return ml_collections.ConfigDict(dict(
      num_roadgraph_samples=20000, num_targets=8, num_agents=8, num_polylines=16,
      points_per_polyline=10, batch_size=2, eval_batch_size=2, shuffle_buffer=4, seed=0,
      skip_corrupt=False, parse_batch_size=2, num_parallel_calls=1, cache_examples=False,
      preprocessed_dir=""))

