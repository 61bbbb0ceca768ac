"""The tf.data pipeline: order, resume, eval padding, sharding and bad input."""

import ml_collections
import numpy as np
import pytest

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import pipeline
from pnf_jax.data import records as records_lib
from pnf_jax.data import sidecar, womd_spec
from pnf_jax.mllm import vocab
from tests.data import womd_records


def data_config(**overrides):
  cfg = dict(num_roadgraph_samples=20000, num_targets=8, num_agents=8, num_polylines=16,
             points_per_polyline=10, batch_size=2, eval_batch_size=3, shuffle_buffer=4, seed=0,
             skip_corrupt=False, parse_batch_size=2, num_parallel_calls=2, cache_examples=False,
             preprocessed_dir="")
  cfg.update(overrides)
  return ml_collections.ConfigDict(cfg)


@pytest.fixture(scope="module")
def shards(tmp_path_factory, womd_fixture):
  """3 shards x 3 records, each scenario with its own id (real content, renamed)."""
  (example,) = womd_records.read_examples(womd_fixture)
  root = tmp_path_factory.mktemp("shards")
  paths = []
  for s in range(3):
    examples = [womd_records.variant(example, lambda f: None, scenario_id=f"s{s}r{r}")
                for r in range(3)]
    paths.append(str(womd_records.write_records(root / f"train.tfrecord-{s:05d}-of-00003",
                                                examples)))
  return paths


def _ids(batches):
  return [i for b in batches for i, v in zip(b.scenario_ids(), b.scenario_valid) if i]


def _take(iterator, n):
  return [next(iterator) for _ in range(n)]


def test_eval_is_one_padded_pass_over_every_scenario(shards):
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  stats = records_lib.PipelineStats()
  batches = list(pipeline.iterate_batches(",".join(shards), cfg, layout, training=False, seed=0,
                                          stats=stats))
  assert len(batches) == 3  # 9 scenarios in batches of 3
  for b in batches:
    b.validate(layout)
  assert sorted(_ids(batches)) == sorted(f"s{s}r{r}" for s in range(3) for r in range(3))
  assert stats.records_read == 9 and stats.scenarios_without_target == 0


def test_eval_pads_the_last_batch_with_invalid_rows(shards):
  cfg = data_config(eval_batch_size=4)
  layout = pipeline.layout_from_config(cfg)
  batches = list(pipeline.iterate_batches(shards, cfg, layout, training=False, seed=0))
  assert [b.batch_size for b in batches] == [4, 4, 4]
  last = batches[-1]
  np.testing.assert_array_equal(last.scenario_valid, [True, False, False, False])
  assert not last.targets.valid[1:].any() and not last.tracks.valid[1:].any()


def test_training_order_is_deterministic_per_seed_and_resumes_exactly(shards):
  cfg = data_config(parse_batch_size=1)  # also covers re-assembling parsed chunks
  layout = pipeline.layout_from_config(cfg)
  run = lambda seed, start=0: pipeline.iterate_batches(
      shards, cfg, layout, training=True, seed=seed, start_batch=start)
  first = _ids(_take(run(0), 9))  # 18 records: two epochs of 9
  assert first == _ids(_take(run(0), 9))
  assert first != _ids(_take(run(1), 9))
  assert sorted(first[:9]) == sorted(first[9:])  # each epoch sees each scenario once
  assert first[:9] != first[9:]  # and epochs are shuffled differently
  # Resuming at batch 5 (in the second epoch) continues exactly where an unbroken run is.
  assert _ids(_take(run(0, start=5), 4)) == first[10:18]


def test_cached_training_transforms_once_and_keeps_the_order_contract(shards, monkeypatch):
  cfg = data_config(cache_examples=True)
  layout = pipeline.layout_from_config(cfg)
  transformed = []
  real_transform = pipeline.transform_lib.transform
  # Counts the scenarios the traced transform sees (a py_function runs once per call).
  def counting_transform(parsed, lay):
    out = real_transform(parsed, lay)
    tf = pipeline.tf
    tf.py_function(lambda ids: transformed.extend(ids.numpy().tolist()),
                   [parsed["scenario/id"]], [])
    return out
  monkeypatch.setattr(pipeline.transform_lib, "transform", counting_transform)
  run = lambda seed, start=0: pipeline.iterate_batches(
      shards, cfg, layout, training=True, seed=seed, start_batch=start)
  first = _ids(_take(run(0), 13))  # 26 of 27 scenarios: three epochs of 9
  assert len(transformed) == 9  # one pass over the files, however many epochs follow
  assert first == _ids(_take(run(0), 13))
  assert first != _ids(_take(run(1), 13))
  epochs = [first[:9], first[9:18]]
  assert sorted(epochs[0]) == sorted(epochs[1]) == sorted(f"s{s}r{r}" for s in range(3)
                                                          for r in range(3))
  assert epochs[0] != epochs[1]
  assert _ids(_take(run(0, start=5), 4)) == first[10:18]
  batch = next(run(0))
  batch.validate(layout, training=True)
  uncached = next(pipeline.iterate_batches(shards, data_config(), layout, training=False, seed=0))
  row = {i: k for k, i in enumerate(uncached.scenario_ids())}[batch.scenario_ids()[0]]
  cached, full = batch_lib.flatten(batch), batch_lib.flatten(uncached)
  for name in ("agents/features", "roadgraph/features", "targets/future_xy", "mllm/agent_multihot"):
    np.testing.assert_array_equal(cached[name][0], full[name][row])
  # Training batches carry no eval-only tracks (cached or not): those fields have no agents.
  assert uncached.tracks.valid[row].any()
  streamed = next(pipeline.iterate_batches(shards, data_config(), layout, training=True, seed=0))
  streamed.validate(layout, training=True)
  for tracks in (batch.tracks, streamed.tracks):
    for value in vars(tracks).values():
      assert value.shape[:2] == (batch.batch_size, 0)
  with pytest.raises(ValueError, match="tracks.trajectory"):
    batch.validate(layout)  # an eval batch has every agent's track


@pytest.mark.parametrize("cached", [False, True])
def test_row_sharding_gives_each_process_its_rows_of_one_processs_batches(shards, cached):
  """process_sharding "rows": 2 processes' batches (2 rows each) are, side by side, the batches
  of 1 process (4 rows), from the start and on resume."""
  one = data_config(batch_size=4, cache_examples=cached)
  layout = pipeline.layout_from_config(one)
  alone = _take(pipeline.iterate_batches(shards, one, layout, training=True, seed=0), 5)
  two = data_config(batch_size=2, cache_examples=cached, process_sharding="rows")
  for start in (0, 3):
    parts = [_take(pipeline.iterate_batches(shards, two, layout, training=True, seed=0,
                                            start_batch=start, process_index=i,
                                            process_count=2), 5 - start) for i in range(2)]
    for whole, halves in zip(alone[start:], zip(*parts)):
      assert whole.scenario_ids() == halves[0].scenario_ids() + halves[1].scenario_ids()
      np.testing.assert_array_equal(whole.agents.features, np.concatenate(
          [h.agents.features for h in halves]))
  with pytest.raises(ValueError, match="process_sharding"):
    next(pipeline.iterate_batches(shards, data_config(process_sharding="hosts"), layout,
                                  training=True, seed=0))


def test_process_shards_are_disjoint_and_cover_all_files(shards):
  parts = [pipeline.process_files(shards, i, 2) for i in range(2)]
  assert sorted(parts[0] + parts[1]) == sorted(shards) and not set(parts[0]) & set(parts[1])
  with pytest.raises(ValueError, match="gets none"):
    pipeline.process_files(shards, 3, 4)


def _corrupt_copy(src, dst, mode):
  raw = open(src, "rb").read()
  third = len(raw) // 3
  data = bytearray(raw)
  if mode == "crc":
    data[third + 5000] ^= 0xFF  # inside record 1's payload
  else:
    data = data[:2 * third + 1000]  # record 2 truncated
  open(dst, "wb").write(bytes(data))
  return str(dst)


@pytest.mark.parametrize("mode,good", [("crc", 1), ("truncated", 2)])
def test_corrupt_record_names_file_and_record_or_is_skipped_and_counted(shards, tmp_path, mode,
                                                                        good):
  bad = _corrupt_copy(shards[0], tmp_path / "bad.tfrecord", mode)
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  with pytest.raises(records_lib.CorruptRecordError) as err:
    list(pipeline.iterate_batches([bad, shards[1]], cfg, layout, training=False, seed=0))
  assert "bad.tfrecord" in str(err.value) and f"record {good}" in str(err.value)
  cfg = data_config(skip_corrupt=True)
  stats = records_lib.PipelineStats()
  batches = list(pipeline.iterate_batches([bad, shards[1]], cfg, layout, training=False, seed=0,
                                          stats=stats))
  assert len(_ids(batches)) == good + 3
  assert stats.corrupt_records == 1 and "bad.tfrecord: record" in stats.corrupt_files[0]


def test_a_corrupt_first_record_of_the_first_shard_is_named_or_skipped(shards, tmp_path):
  raw = bytearray(open(shards[0], "rb").read())
  raw[5000] ^= 0xFF  # inside record 0's payload
  bad = tmp_path / "first.tfrecord"
  bad.write_bytes(bytes(raw))
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  with pytest.raises(records_lib.CorruptRecordError, match="first.tfrecord: record 0"):
    list(pipeline.iterate_batches([str(bad), shards[1]], cfg, layout, training=False, seed=0))
  stats = records_lib.PipelineStats()
  batches = list(pipeline.iterate_batches([str(bad), shards[1]], data_config(skip_corrupt=True),
                                          layout, training=False, seed=0, stats=stats))
  assert len(_ids(batches)) == 3 and stats.corrupt_records == 1  # shard 1's three records


def test_schema_error_names_file_record_key_and_shapes(womd_fixture, tmp_path):
  (example,) = womd_records.read_examples(womd_fixture)
  def shorten(f):
    del f["roadgraph_samples/type"].int64_list.value[-10:]
  path = womd_records.write_records(tmp_path / "schema.tfrecord",
                                    [example, womd_records.variant(example, shorten)])
  cfg = data_config(eval_batch_size=2)
  layout = pipeline.layout_from_config(cfg)
  with pytest.raises(womd_spec.SchemaError) as err:
    list(pipeline.iterate_batches(str(path), cfg, layout, training=False, seed=0))
  message = str(err.value)
  assert "schema.tfrecord: record 1" in message and "roadgraph_samples/type" in message
  assert "[20000, 1]" in message and "19990" in message


def test_v12_record_with_v10_config_fails_fast_with_the_fix(womd_fixture, tmp_path):
  (example,) = womd_records.read_examples(womd_fixture)
  path = womd_records.write_records(tmp_path / "v12.tfrecord",
                                    [womd_records.variant(example, _grow_roadgraph)])
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg)
  with pytest.raises(womd_spec.SchemaError, match="num_roadgraph_samples=30000"):
    next(pipeline.iterate_batches(str(path), cfg, layout, training=False, seed=0))
  cfg = data_config(num_roadgraph_samples=30000)
  (batch,) = list(pipeline.iterate_batches(str(path), cfg, layout, training=False, seed=0))
  assert batch.scenario_valid[0] and batch.roadgraph.valid[0].any()


def test_the_roadgraph_length_is_read_from_the_first_record_when_unset(womd_fixture, tmp_path):
  """data.num_roadgraph_samples=0: a v1.0/v1.1 record (20000) and a v1.2+ one (30000) each
  set it, and both read as with the number given."""
  (example,) = womd_records.read_examples(womd_fixture)
  v12 = womd_records.write_records(tmp_path / "v12.tfrecord",
                                   [womd_records.variant(example, _grow_roadgraph)])
  v10 = womd_records.write_records(tmp_path / "v10.tfrecord", [example])
  for path, length in ((v10, 20000), (v12, 30000)):
    cfg = data_config(num_roadgraph_samples=0, train_files="", eval_files=str(path))
    assert pipeline.resolve_roadgraph_samples(cfg) == length == cfg.num_roadgraph_samples
    auto = data_config(num_roadgraph_samples=0)
    layout = pipeline.layout_from_config(auto)
    (got,) = list(pipeline.iterate_batches(str(path), auto, layout, training=False, seed=0))
    (want,) = list(pipeline.iterate_batches(str(path), data_config(num_roadgraph_samples=length),
                                            layout, training=False, seed=0))
    for name, value in batch_lib.flatten(want).items():
      np.testing.assert_array_equal(batch_lib.flatten(got)[name], value, err_msg=name)
  with pytest.raises(ValueError, match="no file has a readable record"):
    pipeline.resolve_roadgraph_samples(data_config(num_roadgraph_samples=0, train_files="",
                                                   eval_files="", test_files=""))


def _grow_roadgraph(f):
  for key, per in (("xyz", 3), ("dir", 3)):
    f[f"roadgraph_samples/{key}"].float_list.value.extend([0.0] * 10000 * per)
  for key in ("type", "id", "valid"):
    f[f"roadgraph_samples/{key}"].int64_list.value.extend([0] * 10000)


def test_nan_states_become_invalid_and_no_target_scenarios_are_counted(womd_fixture, tmp_path):
  (example,) = womd_records.read_examples(womd_fixture)
  ttp = np.flatnonzero(np.array(example.features.feature["state/tracks_to_predict"].int64_list.value) > 0)
  def poison(f):
    f["state/current/x"].float_list.value[int(ttp[0])] = float("nan")
    f["state/past/y"].float_list.value[int(ttp[1]) * 10 + 3] = float("inf")
  def no_targets(f):
    f["state/tracks_to_predict"].int64_list.value[:] = [0] * 128
  path = womd_records.write_records(tmp_path / "nan.tfrecord", [
      womd_records.variant(example, poison, "nan"),
      womd_records.variant(example, no_targets, "empty")])
  cfg = data_config(eval_batch_size=2)
  layout = pipeline.layout_from_config(cfg)
  stats = records_lib.PipelineStats()
  (batch,) = list(pipeline.iterate_batches(str(path), cfg, layout, training=False, seed=0,
                                           stats=stats))
  assert stats.nonfinite_states == 2 and stats.scenarios_without_target == 1
  np.testing.assert_array_equal(batch.scenario_valid, [True, False])
  # The NaN target is no longer valid at the current step, so it is not a target any more.
  assert int(ttp[0]) not in batch.targets.slot[0] and int(ttp[1]) in batch.targets.slot[0]
  assert not batch.tracks.valid[0, ttp[0], 10] and not batch.tracks.valid[0, ttp[1], 3]
  for value in (batch.agents.features, batch.roadgraph.features, batch.tracks.trajectory,
                batch.targets.future_xy):
    assert np.isfinite(value).all()
  assert not batch.targets.valid[1].any()


def _write_sidecars(shards, directory, corrupt_order=False):
  for s, shard in enumerate(shards):
    ids = [f"s{s}r{r}" for r in range(3)]
    if corrupt_order:
      ids = ids[::-1]
    agent = np.zeros((3, 128, vocab.AGENT_MULTIHOT_DIM), np.float32)
    agent[:, :, 0] = np.arange(128)[None] + 1000 * np.arange(3)[:, None]  # encodes the slot
    scene = np.full((3, vocab.SCENE_MULTIHOT_DIM), s, np.float32)
    sidecar.write_shard(sidecar.sidecar_path(shard, str(directory)), ids, agent, scene)


def test_sidecars_are_zipped_in_and_gathered_per_context_agent(shards, tmp_path):
  _write_sidecars(shards, tmp_path)
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg, multihot_dims=vocab.MULTIHOT_DIMS)
  batches = list(pipeline.iterate_batches(shards, cfg, layout, training=False, seed=0,
                                          sidecar_dir=str(tmp_path)))
  for b in batches:
    b.validate(layout)
    for row, sid in enumerate(b.scenario_ids()):
      if not sid:
        continue
      record = int(sid[-1])
      slots = b.agents.slot[row]
      expected = np.where(slots >= 0, slots + 1000 * record, 0)
      np.testing.assert_array_equal(b.mllm.agent_multihot[row, ..., 0], expected)
      scene = b.mllm.scene_multihot[row]  # [T,D_s]: the scenario's answers per real target
      targets = b.targets.valid[row]
      assert (scene[targets] == int(sid[1])).all() and not scene[~targets].any()


def test_misaligned_or_missing_sidecars_are_clear_errors(shards, tmp_path):
  cfg = data_config()
  layout = pipeline.layout_from_config(cfg, multihot_dims=vocab.MULTIHOT_DIMS)
  with pytest.raises(FileNotFoundError, match="no MLLM sidecar"):
    next(pipeline.iterate_batches(shards, cfg, layout, training=False, seed=0,
                                  sidecar_dir=str(tmp_path)))
  _write_sidecars(shards, tmp_path, corrupt_order=True)
  with pytest.raises(ValueError, match="do not match the shards"):
    list(pipeline.iterate_batches(shards, cfg, layout, training=False, seed=0,
                                  sidecar_dir=str(tmp_path)))


@pytest.mark.parametrize("cached", [False, True])
def test_training_on_files_without_records_fails_instead_of_spinning(shards, tmp_path, cached):
  empty = tmp_path / "empty.tfrecord"
  empty.write_bytes(b"")
  cfg = data_config(cache_examples=cached)
  layout = pipeline.layout_from_config(cfg)
  with pytest.raises(ValueError, match="no records") as err:
    next(pipeline.iterate_batches([str(empty)], cfg, layout, training=True, seed=0))
  assert "empty.tfrecord" in str(err.value)


def test_an_epoch_of_only_corrupt_records_fails_instead_of_spinning(shards, tmp_path):
  raw = bytearray(open(shards[0], "rb").read())
  for k in range(0, len(raw), 997):  # damage every record's payload
    raw[k + 40 if k + 40 < len(raw) else k] ^= 0xFF
  bad = tmp_path / "all_bad.tfrecord"
  bad.write_bytes(bytes(raw))
  cfg = data_config(skip_corrupt=True)
  layout = pipeline.layout_from_config(cfg)
  stats = records_lib.PipelineStats()
  with pytest.raises(ValueError, match="yielded no records") as err:
    next(pipeline.iterate_batches([str(bad)], cfg, layout, training=True, seed=0, stats=stats))
  assert "all_bad.tfrecord" in str(err.value) and stats.corrupt_records >= 1
  # Good files still train, through the same marked epochs, in the same order as before.
  batches = _take(pipeline.iterate_batches(shards, data_config(), layout, training=True,
                                           seed=0), 6)
  assert len(set(_ids(batches))) == 9
