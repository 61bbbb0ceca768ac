"""Preprocessed training shards: the raw shards' batches, built once, rebuilt when stale."""

import hashlib
import json
import os

import jax
import numpy as np
import pytest
import tensorflow as tf

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import pipeline
from pnf_jax.data import preprocessed
from pnf_jax.data import records as records_lib
from pnf_jax.mllm import vocab
from tests.data import womd_records
from tests.data.test_pipeline import (_corrupt_copy, _ids, _take, _write_sidecars, data_config,
                                      shards)  # pylint: disable=unused-import


def _arrays(batch):
  return batch_lib.flatten(batch)


def _assert_same_batches(got, want):
  assert len(got) == len(want)
  for g, w in zip(got, want):
    g, w = _arrays(g), _arrays(w)
    assert g.keys() == w.keys()
    for name in w:
      assert g[name].dtype == w[name].dtype, name
      np.testing.assert_array_equal(g[name], w[name], err_msg=name)


def _count_transforms(monkeypatch) -> list:
  """Makes the traced transform append each scenario id it transforms to the returned list."""
  seen = []
  real = pipeline.transform_lib.transform
  def counting(parsed, layout):
    out = real(parsed, layout)
    tf.py_function(lambda ids: seen.extend(ids.numpy().tolist()), [parsed["scenario/id"]], [])
    return out
  monkeypatch.setattr(pipeline.transform_lib, "transform", counting)
  return seen


@pytest.mark.parametrize("mllm", [False, True])
def test_preprocessed_batches_are_the_raw_ones_in_order_and_on_resume(shards, tmp_path,
                                                                      monkeypatch, mllm):
  sidecar_dir = None
  if mllm:
    sidecar_dir = str(tmp_path / "sidecars")
    _write_sidecars(shards, sidecar_dir)
  raw_cfg = data_config()
  layout = pipeline.layout_from_config(raw_cfg, multihot_dims=vocab.MULTIHOT_DIMS if mllm else (0, 0))
  run = lambda cfg, start=0, stats=None: pipeline.iterate_batches(
      shards, cfg, layout, training=True, seed=0, start_batch=start, sidecar_dir=sidecar_dir,
      stats=stats)
  raw = _take(run(raw_cfg), 10)  # 20 of 18 records: past the second epoch
  cfg = data_config(preprocessed_dir=str(tmp_path / "pre"))
  seen = _count_transforms(monkeypatch)
  stats = records_lib.PipelineStats()
  first = _take(run(cfg, stats=stats), 10)
  assert len(seen) == 9  # built once, in one pass over the 9 scenarios
  _assert_same_batches(first, raw)
  assert stats.records_read == 20 and stats.scenarios_without_target == 0
  for batch in first:
    batch.validate(layout, training=True)
  if mllm:
    assert first[0].mllm.agent_multihot.any() and first[0].mllm.scene_multihot.any()
  # A second run, and a resumed one, read the files: no transform, the same batches.
  _assert_same_batches(_take(run(cfg), 10), raw)
  _assert_same_batches(_take(run(cfg, start=5), 5), raw[5:])
  assert len(seen) == 9
  built = sorted(os.listdir(tmp_path / "pre"))
  assert len(built) == 1  # one format folder: three files and their manifests
  names = sorted(os.listdir(tmp_path / "pre" / built[0]))
  assert len(names) == 6 and all(n.endswith((".tfrecord", ".tfrecord.json")) for n in names)


def test_stale_missing_or_half_written_files_are_built_again(shards, tmp_path, monkeypatch):
  local = [str(tmp_path / os.path.basename(s)) for s in shards]
  for src, dst in zip(shards, local):
    tf.io.gfile.copy(src, dst)
  cfg = data_config(preprocessed_dir=str(tmp_path / "pre"))
  layout = pipeline.layout_from_config(cfg)
  stats = records_lib.PipelineStats()
  paths, records = pipeline.preprocess_shards(local, cfg, layout, sidecar_dir=None, stats=stats)
  assert records == 9 and all(os.path.exists(p) for p in paths)
  seen = _count_transforms(monkeypatch)
  again = lambda: pipeline.preprocess_shards(local, cfg, layout, sidecar_dir=None,
                                             stats=records_lib.PipelineStats())
  assert again() == (paths, 9) and not seen
  # Shard 0 rewritten with other records (size and mtime change), shard 1's file deleted, and
  # shard 2's build killed before its manifest: each one is built again, and only those.
  tf.io.gfile.copy(shards[1], local[0], overwrite=True)
  os.utime(local[0], ns=(1, 1))
  os.remove(paths[1])
  os.remove(paths[2] + ".json")
  with open(paths[2] + ".tmp-1234", "wb") as f:
    f.write(b"half")
  assert again() == (paths, 9)
  assert sorted(seen) == sorted(f"s{s}r{r}".encode() for s in (1, 1, 2) for r in range(3))
  ids = _ids(_take(pipeline.iterate_batches(local, cfg, layout, training=True, seed=0), 5))
  assert sorted(ids[:9]) == sorted(f"s{s}r{r}" for s in (1, 1, 2) for r in range(3))


# The stored fields of each FORMAT_VERSION at one fixed layout (a digest of their names, shapes
# and dtypes in record order). Changing what a record holds needs a new FORMAT_VERSION and its
# row here; a changed field under the same version fails below.
STORED_FIELDS_BY_VERSION = {2: "a982fba908132d23", 3: "bf0023a1da92f7a1"}


def test_the_format_version_changes_with_the_stored_fields():
  layout = batch_lib.BatchLayout(num_targets=2, num_agents=3, num_polylines=4,
                                 points_per_polyline=5, agent_multihot_dim=6, scene_multihot_dim=7)
  fields = [(name, list(shape), str(dtype)) for name, shape, dtype in
            preprocessed.stored_fields(layout)]
  digest = hashlib.sha256(json.dumps(fields).encode()).hexdigest()[:16]
  assert STORED_FIELDS_BY_VERSION.get(preprocessed.FORMAT_VERSION) == digest, (
      f"the stored fields are now {digest} under FORMAT_VERSION {preprocessed.FORMAT_VERSION}: "
      "bump pnf_jax.data.preprocessed.FORMAT_VERSION and record the new digest here")
  assert preprocessed.format_folder(layout, data_config()).startswith(
      f"v{preprocessed.FORMAT_VERSION}-")


def test_the_womd_configs_folders_keep_their_names():
  """Folders already built for the WOMD config are not orphaned by a change that leaves their
  bytes alone (a new setting that WOMD does not use must stay out of their digest)."""
  from configs import womd_wayformer  # pylint: disable=g-import-not-at-top
  cfg = womd_wayformer.get_config("").data
  cfg.num_roadgraph_samples = 20000  # as read from a v1.0/v1.1 record (the default 0 reads it)
  assert preprocessed.format_folder(pipeline.layout_from_config(cfg), cfg) == "v3-72d60d19e4cc"
  assert preprocessed.format_folder(pipeline.layout_from_config(
      cfg, multihot_dims=vocab.MULTIHOT_DIMS), cfg) == "v3-a12d7047bdcc"


def test_another_layout_or_parse_setting_gets_its_own_folder():
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  digests = {preprocessed.format_folder(layout, cfg),
             preprocessed.format_folder(pipeline.layout_from_config(
                 data_config(num_agents=16), multihot_dims=(0, 0)), cfg),
             preprocessed.format_folder(pipeline.layout_from_config(cfg, multihot_dims=vocab.MULTIHOT_DIMS), cfg),
             preprocessed.format_folder(layout, data_config(skip_corrupt=True)),
             preprocessed.format_folder(pipeline.layout_from_config(
                 data_config(dataset="nuscenes")), data_config(dataset="nuscenes"))}
  assert len(digests) == 5


def test_a_changed_sidecar_rebuilds_the_file(shards, tmp_path):
  sidecar_dir = str(tmp_path / "sidecars")
  _write_sidecars(shards, sidecar_dir)
  cfg = data_config(preprocessed_dir=str(tmp_path / "pre"))
  layout = pipeline.layout_from_config(cfg, multihot_dims=vocab.MULTIHOT_DIMS)
  build = lambda: pipeline.preprocess_shards(shards[:1], cfg, layout, sidecar_dir=sidecar_dir,
                                             stats=records_lib.PipelineStats())
  (path,), _ = build()
  source = records_lib.file_identity(shards[0])
  sidecar = records_lib.file_identity(pipeline._sidecar_file(shards[0], sidecar_dir))
  assert preprocessed.usable_manifest(path, source, sidecar)[1] == ""
  os.utime(pipeline._sidecar_file(shards[0], sidecar_dir), ns=(5, 5))
  sidecar = records_lib.file_identity(pipeline._sidecar_file(shards[0], sidecar_dir))
  assert "sidecar changed" in preprocessed.usable_manifest(path, source, sidecar)[1]
  build()
  assert preprocessed.usable_manifest(path, source, sidecar)[1] == ""


def test_corrupt_raw_records_skipped_at_build_are_counted_on_every_run(shards, tmp_path):
  bad = _corrupt_copy(shards[0], tmp_path / "bad.tfrecord", "crc")
  cfg = data_config(skip_corrupt=True, preprocessed_dir=str(tmp_path / "pre"))
  layout = pipeline.layout_from_config(cfg)
  for _ in range(2):  # the build, then a run that reads the built files
    stats = records_lib.PipelineStats()
    ids = _ids(_take(pipeline.iterate_batches([bad, shards[1]], cfg, layout, training=True,
                                              seed=0, stats=stats), 2))
    assert sorted(ids) == sorted(["s0r0", "s1r0", "s1r1", "s1r2"])  # one epoch of 4
    assert stats.corrupt_records == 1 and "bad.tfrecord: record 1" in stats.corrupt_files[0]


def test_a_damaged_preprocessed_file_is_named(shards, tmp_path):
  cfg = data_config(preprocessed_dir=str(tmp_path / "pre"))
  layout = pipeline.layout_from_config(cfg)
  (path,), _ = pipeline.preprocess_shards(shards[:1], cfg, layout, sidecar_dir=None,
                                          stats=records_lib.PipelineStats())
  data = bytearray(open(path, "rb").read())
  data[len(data) // 2] ^= 0xFF
  open(path, "wb").write(bytes(data))  # same size; the manifest still matches the shard
  with pytest.raises(records_lib.CorruptRecordError, match=os.path.basename(path)):
    next(pipeline.iterate_batches(shards[:1], cfg, layout, training=True, seed=0))


def test_records_of_another_size_fail_with_the_reason():
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  size = preprocessed.record_bytes(layout)
  with pytest.raises(tf.errors.InvalidArgumentError, match=f"not {size} bytes"):
    preprocessed.decode(tf.constant([b"\0" * (size + 4)]), layout)
  fields, counters = preprocessed.decode(tf.constant([b"\0" * size] * 2), layout)
  fields.update({f"counters/{k}": v for k, v in counters.items()})
  spec = {name: (shape, dtype) for name, shape, dtype in preprocessed.stored_fields(layout)}
  assert fields.keys() == spec.keys()
  for name, value in fields.items():
    assert tuple(value.shape) == (2, *spec[name][0]) and value.dtype == spec[name][1], name


def test_bad_shards_or_sidecars_at_build_time_get_the_raw_readers_errors(shards, tmp_path):
  cfg = data_config(preprocessed_dir=str(tmp_path / "pre"))
  layout = pipeline.layout_from_config(cfg)
  bad = _corrupt_copy(shards[0], tmp_path / "bad.tfrecord", "crc")
  with pytest.raises(records_lib.CorruptRecordError, match="bad.tfrecord: record 1"):
    next(pipeline.iterate_batches([bad], cfg, layout, training=True, seed=0))
  sidecar_dir = str(tmp_path / "sidecars")
  _write_sidecars(shards, sidecar_dir, corrupt_order=True)
  layout = pipeline.layout_from_config(cfg, multihot_dims=vocab.MULTIHOT_DIMS)
  with pytest.raises(ValueError, match="do not match the shards"):
    next(pipeline.iterate_batches(shards, cfg, layout, training=True, seed=0,
                                  sidecar_dir=sidecar_dir))
  assert not [n for _, _, names in os.walk(tmp_path / "pre") for n in names]  # nothing half-made


def test_the_tool_builds_what_the_training_run_then_reads(shards, tmp_path, monkeypatch):
  import subprocess
  import sys
  from configs import womd_wayformer
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  overrides = [f"--config.data.train_files={','.join(shards)}",
               f"--config.data.preprocessed_dir={tmp_path / 'pre'}"]
  done = subprocess.run([sys.executable, os.path.join(root, "tools", "preprocess.py"),
                         "--config=" + os.path.join(root, "configs", "womd_wayformer.py")
                         + ":baseline,tiny", *overrides], capture_output=True, text=True,
                        cwd=root, check=False,
                        env={**os.environ, "PYTHONPATH": root})  # this checkout's pnf_jax
  assert done.returncode == 0, done.stderr[-2000:]
  assert "3 shards, 9 scenarios ready in" in done.stdout
  config = womd_wayformer.get_config("baseline,tiny")
  config.data.train_files = ",".join(shards)
  config.data.preprocessed_dir = str(tmp_path / "pre")
  layout = pipeline.layout_from_config(config.data, multihot_dims=(0, 0))
  seen = _count_transforms(monkeypatch)
  next(pipeline.iterate_batches(config.data.train_files, config.data, layout, training=True,
                                seed=0))
  assert not seen  # the run found every file built


def _target_examples(batches) -> dict[tuple[float, float], dict[str, np.ndarray]]:
  """Every valid target's per-target fields, by (its scene answer, its own agent answer):
  the shard and the record and slot under `_write_sidecars`' answers."""
  out = {}
  for batch in batches:
    fields = _arrays(batch)
    names = [k for k in fields if k not in batch_lib.ROW_FIELDS and
             not k.startswith(batch_lib.EVAL_ONLY_PART + "/")]
    for b, t in zip(*np.nonzero(batch.targets.valid)):
      key = (float(batch.mllm.scene_multihot[b, t, 0]), float(batch.mllm.agent_multihot[b, t, 0, 0]))
      assert key not in out
      out[key] = {k: fields[k][b, t] for k in names}
  return out


def _assert_same_examples(got, want):
  assert got.keys() == want.keys()
  for key, fields in want.items():
    for name, value in fields.items():
      # The transform's float results may differ in the last bits with the chunk it ran in.
      tolerance = dict(rtol=1e-5, atol=1e-5) if value.dtype == np.float32 else dict(rtol=0, atol=0)
      np.testing.assert_allclose(got[key][name], value, err_msg=f"{key} {name}", **tolerance)


# Targets kept per record of each shard (of the fixture's 8): full, partial and empty scenarios.
KEPT_TARGETS = ((2, 0, 3), (4, 1, 3), (1, 1, 1))


@pytest.fixture(scope="module")
def uneven_shards(tmp_path_factory, womd_fixture):
  """3 shards x 3 records (ids s<shard>r<record>) with KEPT_TARGETS targets each."""
  (example,) = womd_records.read_examples(womd_fixture)
  root = tmp_path_factory.mktemp("uneven")
  paths = []
  for s, kept in enumerate(KEPT_TARGETS):
    def keep(k):
      def edit(features):
        flags = features["state/tracks_to_predict"].int64_list.value
        on = [i for i, v in enumerate(flags) if v][k:]
        for i in on:
          flags[i] = 0
      return edit
    examples = [womd_records.variant(example, keep(k), scenario_id=f"s{s}r{r}")
                for r, k in enumerate(kept)]
    paths.append(str(womd_records.write_records(root / f"train.tfrecord-{s:05d}-of-00003",
                                                examples)))
  return paths


def test_packed_files_hold_each_target_once_in_full_rows(uneven_shards, tmp_path):
  sidecar_dir = str(tmp_path / "sidecars")
  _write_sidecars(uneven_shards, sidecar_dir)
  raw_cfg = data_config(num_targets=4, batch_size=2)
  layout = pipeline.layout_from_config(raw_cfg, multihot_dims=vocab.MULTIHOT_DIMS)
  def run(cfg, rows):  # the first `rows` rows, each a Batch of one
    batches = _take(pipeline.iterate_batches(uneven_shards, cfg, layout, training=True, seed=0,
                                             sidecar_dir=sidecar_dir), -(-rows // 2))
    return [jax.tree.map(lambda x, i=i: x[i:i + 1], b) for b in batches for i in range(2)][:rows]
  raw = run(raw_cfg, 9)  # one epoch: a scenario a row
  want = _target_examples(raw)
  assert len(want) == sum(map(sum, KEPT_TARGETS))
  cfg = data_config(num_targets=4, batch_size=2, preprocessed_dir=str(tmp_path / "pre"),
                    pack_targets=True)
  paths, rows = pipeline.preprocess_shards(uneven_shards, cfg, layout, sidecar_dir=sidecar_dir,
                                           stats=records_lib.PipelineStats())
  assert rows == 5  # 5, 8 and 3 targets, 4 to a row
  assert [preprocessed.read_manifest(p)["packed"] for p in paths] == [
      dict(scenarios=3, targets=sum(kept), scenarios_without_target=kept.count(0))
      for kept in KEPT_TARGETS]
  packed = run(cfg, rows)  # one epoch of rows
  _assert_same_examples(_target_examples(packed), want)  # the SC's answers included
  assert sorted(int(b.targets.valid.sum()) for b in packed) == [1, 3, 4, 4, 4]
  for b in packed:
    b.validate(layout, training=True)
    assert b.scenario_valid.all()
    spare = ~b.targets.valid
    assert not b.mllm.scene_multihot[spare].any() and (b.targets.slot[spare] == -1).all()
  assert sorted(i for b in packed for i in b.scenario_ids()) == [
      "s0r0", "s0r2", "s1r0", "s1r1", "s2r0"]  # each row's first target's
  assert preprocessed.format_folder(layout, cfg) != preprocessed.format_folder(layout, raw_cfg)
  with pytest.raises(ValueError, match="pack_targets.*preprocessed_dir"):
    run(data_config(num_targets=4, batch_size=2, pack_targets=True), 1)
