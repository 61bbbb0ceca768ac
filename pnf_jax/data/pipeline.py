"""The tf.data input pipeline: WOMD shards -> numpy `Batch`es.

read (file-level interleave, per-process file shards) -> per-epoch seeded shuffle -> batch the
serialized records -> one `tf.io.parse_example` per batch -> vectorised agent-centric transform
(`transform.py`) -> prefetch -> numpy `Batch`.

Order is a pure function of (files, seed, process shard): epoch e shuffles the file list and
the records with seeds derived from (seed, e), so a resumed run skips to batch k by skipping
raw (unparsed) records of the current epoch only. On several processes, `data.process_sharding`
"files" gives each process its own shards (reading scales with the hosts); "rows" has every
process read every shard in the one global order and parse only its rows of each global batch,
so the training batches are those of one process whatever the process count (a run resumes
exactly on another host count; each host reads every byte).

`data.preprocessed_dir` (real WOMD): each training shard is read, parsed and transformed once
into a file of its scenarios there (`preprocessed.py`), which later epochs and runs read with a
copy per scenario; the batches, their order and resume are those of the raw shards. With
`data.pack_targets` those files hold each shard's targets T to a row instead (nuScenes, whose
samples fill few slots): the same examples, no padding slot, in rows of their own.

`tfds:<split>` as a split's files (with `data.tfds_dir`): that split of a built `womd_pnf` TFDS
dataset (pnf_jax/data/tfds, made on Apache Beam), its files shuffled, sharded and resumed as
raw shards.

`data.cache_examples` (small datasets such as the synthetic demo): the training split is read,
parsed and transformed once, in file order, kept in memory as transformed scenarios, and every
epoch is a seeded shuffle of those; later epochs cost no reading, parsing or transform.

The graph carries a batch as its flat fields (`batch.flatten` names) and, beside them, the
transform's counters (`records.PipelineStats` adds them up on the host); `iterate_batches`
yields the typed `Batch`. Training batches (cached or not) carry the tracks (every agent's
91-step track, for the eval's overlap metric: half of a scenario's bytes at small layouts) with
no agents (`batch_spec(..., training=True)`): the train step never reads them, so they are neither
cached, batched nor sent to the devices.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import logging
import os
import re
from typing import Any, Iterator, Sequence

import numpy as np
import tensorflow as tf

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import files as files_lib
from pnf_jax.data import preprocessed as preprocessed_lib
from pnf_jax.data import records as records_lib
from pnf_jax.data import sidecar as sidecar_lib
from pnf_jax.data import transform as transform_lib
from pnf_jax.data import womd_spec
from pnf_jax.data.tfds import reader as tfds_reader

# TF is only the input pipeline here: it must neither grab accelerators nor every CPU thread.
for _kind in ("GPU", "TPU"):
  if tf.config.list_physical_devices(_kind):
    tf.config.set_visible_devices([], _kind)


def layout_from_config(data_config, multihot_dims: tuple[int, int] = (0, 0)
                       ) -> batch_lib.BatchLayout:
  """The batch layout a data config describes; `multihot_dims` are the MLLM multi-hot widths
  (D_a, D_s) of the sidecars joined, (0, 0) without them."""
  timing = womd_spec.timing_of(data_config)
  return batch_lib.BatchLayout(
      num_history=timing.num_history, num_future=timing.num_future, timing=timing,
      num_targets=data_config.num_targets, num_agents=data_config.num_agents,
      num_polylines=data_config.num_polylines,
      points_per_polyline=data_config.points_per_polyline,
      agent_multihot_dim=multihot_dims[0], scene_multihot_dim=multihot_dims[1])


def resolve_roadgraph_samples(data_config, files: Sequence[str] | None = None) -> int:
  """Sets `data_config.num_roadgraph_samples` when it is 0 ("read it from the data"): the
  roadgraph length of the first readable record of `files`, or else of the train (then eval,
  then test) shards, 20000 for WOMD v1.0/v1.1 and 30000 for v1.2+. Every shard is then checked
  against it as before. Returns the value."""
  if data_config.num_roadgraph_samples:
    return int(data_config.num_roadgraph_samples)
  splits = [list(files)] if files else [
      data_config[k] for k in tfds_reader.raw_split_keys(data_config)]
  if not splits and tfds_reader.tfds_split_keys(data_config):
    return 0  # every split is a TFDS dataset's, transformed already: no raw record is read
  for split in splits:  # listed one at a time: a later split is not globbed if unneeded
    for shard in (split if isinstance(split, list) else files_lib.list_shards(split)):
      example = records_lib.read_first_example(shard, data_config.get("skip_corrupt", False))
      if example is None:  # no records (or, under skip_corrupt, a corrupt first one)
        continue
      try:
        n = womd_spec.detect_roadgraph_samples(example)
      except womd_spec.SchemaError as e:
        raise womd_spec.SchemaError(f"{shard}: record 0: {e}") from None
      logging.info("data.num_roadgraph_samples=%d (%s), read from %s", n,
                   womd_spec.format_version(n), shard)
      data_config.num_roadgraph_samples = n
      return n
  raise ValueError("data.num_roadgraph_samples=0 reads the roadgraph length from the data, "
                   "but no file has a readable record: set it (20000 for WOMD v1.0/v1.1, "
                   "30000 for v1.2+)")


def tfds_dir(data_config) -> str:
  """`data.tfds_dir`, which a `tfds:<split>` file spec needs."""
  if not data_config.get("tfds_dir"):
    raise ValueError("a split's files are tfds:<split> but config.data.tfds_dir is empty: set "
                     "it to the built dataset (OUT/womd_pnf/<config>/<version>)")
  return data_config.tfds_dir


def process_files(files: Sequence[str], process_index: int, process_count: int) -> list[str]:
  """This process's share of the shards (round-robin), for multi-host input."""
  mine = list(files)[process_index::process_count]
  if not mine:
    raise ValueError(f"process {process_index} of {process_count} gets none of {len(files)} "
                     "files: use at least as many shards as processes")
  return mine


def _seed(seed: int, *salt: int) -> int:
  digest = hashlib.sha256(repr((seed,) + salt).encode()).digest()
  return int.from_bytes(digest[:7], "little")


def _sidecar_file(shard: str, sidecar_dir: str) -> str:
  path = sidecar_lib.sidecar_path(shard, sidecar_dir)
  if not tf.io.gfile.exists(path):
    raise FileNotFoundError(f"no MLLM sidecar for {shard}: expected {path} "
                            "(run tools/annotate.py, or leave data.sidecar_dir empty)")
  return path


# The pipeline's functions are plain TensorFlow ops with no Python control flow on tensors, so
# tf.data traces them as they are: AutoGraph's source conversion of the transform costs
# seconds at each process's first pipeline (the demo's runs, every test).
_graph_function = tf.autograph.experimental.do_not_convert


def _scenario_reader(files: Sequence[str], data_config, layout: batch_lib.BatchLayout, *,
                     training: bool, sidecar_dir: str | None, stats: records_lib.PipelineStats,
                     source: str):
  """(read_file, to_fields): file index -> its records, and a chunk of records [n] -> the
  chunk's (flat Batch fields, counters), for raw shards (parse, transform, join the sidecars),
  or for the scenarios of preprocessed files or of a womd_pnf TFDS dataset (decode)."""
  file_names = tf.constant(files)
  if source in ("preprocessed", "tfds"):
    @_graph_function
    def read_stored(index):
      return tf.data.TFRecordDataset(tf.gather(file_names, index))

    @_graph_function
    def decode(serialized):
      if source == "preprocessed":  # training fields only
        fields, counters = preprocessed_lib.decode(serialized, layout)
      else:
        fields, counters = tfds_reader.decode(serialized, layout, training)
      return (_with_empty_eval_only_fields(fields, layout) if training else fields), counters
    return read_stored, decode

  reader = records_lib.RecordReader(stats, data_config.skip_corrupt)
  use_sidecar = bool(sidecar_dir)
  sidecars = tf.constant([_sidecar_file(f, sidecar_dir) for f in files] if use_sidecar else [""])

  @_graph_function
  def read_file(index):
    path = tf.gather(file_names, index)
    if data_config.skip_corrupt:
      records = tf.data.Dataset.from_generator(
          reader, args=(path,), output_signature=tf.TensorSpec([], tf.string))
    else:
      records = tf.data.TFRecordDataset(path)
    if not use_sidecar:
      return records
    # Sidecars are aligned record for record with their shard; ids are checked after parsing.
    return tf.data.Dataset.zip((records, tf.data.TFRecordDataset(tf.gather(sidecars, index))))

  spec = womd_spec.parsing_spec(data_config.num_roadgraph_samples, layout.timing)
  sidecar_spec = sidecar_lib.parsing_spec(layout.agent_multihot_dim, layout.scene_multihot_dim)

  @_graph_function
  def parse_and_transform(serialized, side=None):
    parsed = tf.io.parse_example(serialized, spec)
    out, counters = transform_lib.transform(parsed, layout)
    if use_sidecar:
      side = tf.io.parse_example(side, sidecar_spec)
      with tf.control_dependencies([tf.debugging.assert_equal(
          side["scenario/id"], parsed["scenario/id"],
          message="MLLM sidecar out of step with its shard (scenario/id differs)")]):
        agent_rows = tf.identity(side["mllm/agent_multihot"])  # [B,128,D_a]
      slot = out["agents/slot"]
      rows = tf.gather(agent_rows, tf.maximum(slot, 0), batch_dims=1)
      out["mllm/agent_multihot"] = tf.where((slot >= 0)[..., None], rows, 0.0)
      # Each target carries its scenario's answers (batch.MllmFeatures); padding ones none.
      out["mllm/scene_multihot"] = tf.where(
          out["targets/valid"][..., None], side["mllm/scene_multihot"][:, None, :], 0.0)
    else:
      n = tf.shape(out["agents/slot"])
      out["mllm/agent_multihot"] = tf.zeros(tf.concat([n, [layout.agent_multihot_dim]], 0))
      out["mllm/scene_multihot"] = tf.zeros([n[0], n[1], layout.scene_multihot_dim])
    return (_with_empty_eval_only_fields(out, layout) if training else out), counters

  return read_file, parse_and_transform


def _interleave_options(files: Sequence[str]) -> dict[str, Any]:
  cycle = min(len(files), 16)
  return dict(cycle_length=cycle, block_length=1, deterministic=True, num_parallel_calls=cycle)


def _num_calls(data_config) -> int:
  return tf.data.AUTOTUNE if data_config.num_parallel_calls < 0 else data_config.num_parallel_calls


def build_dataset(files: Sequence[str], data_config, layout: batch_lib.BatchLayout, *,
                  training: bool, seed: int, start_batch: int = 0,
                  sidecar_dir: str | None = None,
                  stats: records_lib.PipelineStats | None = None,
                  records_per_epoch: int | None = None, threadpool_size: int | None = None,
                  source: str = "raw", row_shard: tuple[int, int] | None = None
                  ) -> tf.data.Dataset:
  """The tf.data pipeline over `files` (already this process's share), yielding flat
  "part/field" dicts of tensors (`batch.unflatten` makes the Batch).

  training: shuffled and repeated forever, starting at batch `start_batch`.
  not training: one pass in file order, the last batch padded with scenario_valid=False rows.
  source: "raw" shards; "preprocessed" (training only): `preprocessed.py` files, made from raw
  shards whose records they hold one for one, so the batches are those the raw shards give
  (packed files, `data.pack_targets`: rows of their own);
  "tfds": the record files of a womd_pnf split (`tfds/reader.py`).
  row_shard (training only): (process index, process count): `files` are every process's, read
  in the one global order, and this process keeps its rows of each global batch of
  batch_size * count records, parsing only those.
  """
  if source not in SOURCES:
    raise ValueError(f"source {source!r}: expected one of {SOURCES}")
  if source == "preprocessed" and not training:
    raise ValueError("preprocessed files hold training fields only (no eval-only tracks)")
  stored = source != "raw"
  stats = stats if stats is not None else records_lib.PipelineStats()
  files = list(files)
  batch_size = data_config.batch_size if training else data_config.eval_batch_size
  read_file, parse_and_transform = _scenario_reader(
      files, data_config, layout, training=training, sidecar_dir=sidecar_dir, stats=stats,
      source=source)
  interleave = _interleave_options(files)
  # A stored chunk decodes with a few ops whatever its size: one call per batch, and no
  # rebatch copying every field again.
  chunk = batch_size if stored else min(data_config.parse_batch_size, batch_size)
  num_calls = _num_calls(data_config)
  if row_shard is not None and not training:
    raise ValueError("row_shard is for training; evaluation reads each process's own files")
  index, count = row_shard or (0, 1)
  global_batch = batch_size * count

  def own_rows(ds: tf.data.Dataset) -> tf.data.Dataset:
    """Global batches of elements (records, or cached scenarios) -> this process's rows."""
    rows = slice(index * batch_size, (index + 1) * batch_size)
    return ds.batch(global_batch, drop_remainder=True).map(_graph_function(
        lambda *x: tf.nest.map_structure(lambda t: t[rows], x if len(x) > 1 else x[0])))

  if training and data_config.cache_examples:
    # Transform once in file order, keep the scenarios in memory, shuffle them per epoch. The
    # seeded reshuffle makes epoch e's order a function of (seed, e), so a resumed run skips
    # `start_batch` batches of cached scenarios and continues the same sequence.
    scenarios = (tf.data.Dataset.range(len(files)).interleave(read_file, **interleave)
                 .batch(chunk).map(parse_and_transform, num_parallel_calls=num_calls,
                                   deterministic=True)
                 .unbatch().cache())
    scenarios_per_epoch = _records_to_train_on(files, records_per_epoch)
    ds = (scenarios.shuffle(scenarios_per_epoch, seed=_seed(seed, 2),
                            reshuffle_each_iteration=True)
          .repeat().skip(start_batch * global_batch))
    ds = own_rows(ds) if row_shard else ds.batch(batch_size, drop_remainder=True)
    return ds.with_options(_options(threadpool_size)).prefetch(2)

  if training:
    @_graph_function
    def epoch(e):
      order = tf.random.experimental.stateless_shuffle(
          tf.range(len(files)), seed=tf.stack([tf.constant(_seed(seed, 0), tf.int64), e]))
      records = tf.data.Dataset.from_tensor_slices(order).interleave(read_file, **interleave)
      shuffle_seed = tf.constant(_seed(seed, 1), tf.int64) * 1000003 + e
      return records.shuffle(data_config.shuffle_buffer, seed=shuffle_seed,
                             reshuffle_each_iteration=False)

    first_epoch, skip = 0, start_batch * global_batch
    if skip:
      first_epoch, skip = divmod(skip, _records_to_train_on(files, records_per_epoch))
    epochs = tf.data.Dataset.range(first_epoch, 2**62)
    if stored or not data_config.skip_corrupt:
      # Every record is yielded or the read fails, so an epoch is empty only if the files are:
      # checked here once, sparing the per-record marks of `_checked_epochs`.
      _check_files_hold_records(files, records_per_epoch)
      ds = epochs.flat_map(epoch).skip(skip)
    else:
      ds = _checked_epochs(epochs, epoch).skip(skip)
    if row_shard:
      ds = own_rows(ds).unbatch()
  else:
    ds = tf.data.Dataset.range(len(files)).interleave(read_file, **interleave)
  # Parse in chunks of parse_batch_size so that several map calls run in parallel on a large
  # batch, then re-assemble the batch.
  ds = ds.batch(chunk, drop_remainder=False)
  ds = ds.map(parse_and_transform, num_parallel_calls=num_calls, deterministic=True)
  if chunk != batch_size:
    ds = ds.rebatch(batch_size, drop_remainder=training)
  if not training:  # pad the final batch to a fixed size: one compiled eval step
    ds = ds.map(_graph_function(lambda out, counters: (_pad_batch(out, batch_size),
                                                        _pad_batch(counters, batch_size))))
  return ds.with_options(_options(threadpool_size)).prefetch(2)


SOURCES = ("raw", "preprocessed", "tfds")
PROCESS_SHARDINGS = ("files", "rows")
EMPTY_EPOCH_MESSAGE = "an epoch of the training files yielded no records"


def _files_text(files: Sequence[str]) -> str:
  return f"the {len(files)} training files ({', '.join(files[:3])}{', ...' if len(files) > 3 else ''})"


def _records_to_train_on(files: Sequence[str], records_per_epoch: int | None) -> int:
  count = records_per_epoch or records_lib.count_records(files)
  if not count:
    raise ValueError(f"{_files_text(files)} hold no records: nothing to train on")
  return count


def _check_files_hold_records(files: Sequence[str], records_per_epoch: int | None) -> None:
  """Fails unless `files` hold a record: their count when known, else a non-empty file (a
  file of any bytes holds a record or fails to read)."""
  if records_per_epoch == 0 or (records_per_epoch is None and not any(
      records_lib.file_size(f) for f in files)):
    raise ValueError(f"{_files_text(files)} hold no records: nothing to train on")


def _checked_epochs(epochs: tf.data.Dataset, epoch) -> tf.data.Dataset:
  """`epochs.flat_map(epoch)`, failing when an epoch yields nothing (empty shards, or every
  record skipped as corrupt) instead of looping over empty epochs forever.

  Each epoch ends with a marker element; a marker right after another (or first) is an empty
  epoch. The markers are dropped again before the records are parsed.
  """
  def marked(e):
    records = epoch(e)
    flat = tf.nest.flatten(records.element_spec)
    end = tf.nest.pack_sequence_as(records.element_spec,
                                   [tf.zeros([], s.dtype) for s in flat])
    return (records.map(lambda *x: (x[0] if len(x) == 1 else x, False))
            .concatenate(tf.data.Dataset.from_tensors((end, True))))

  def count(seen, item):
    _, is_end = item
    empty = tf.logical_and(is_end, tf.equal(seen, 0))
    with tf.control_dependencies([tf.debugging.Assert(tf.logical_not(empty),
                                                      [tf.constant(EMPTY_EPOCH_MESSAGE)])]):
      seen = tf.where(is_end, tf.constant(0, tf.int64), seen + 1)
    return seen, item

  return (epochs.flat_map(marked).scan(tf.constant(0, tf.int64), count)
          .filter(_graph_function(lambda x, is_end: tf.logical_not(is_end)))
          .map(_graph_function(lambda x, is_end: x)))


def _with_empty_eval_only_fields(fields: dict[str, tf.Tensor], layout) -> dict[str, tf.Tensor]:
  """Replaces the eval-only fields (the tracks) by empty ones of their training shapes."""
  size = tf.shape(fields["scenario_valid"])[0]
  spec = batch_lib.flatten(batch_lib.batch_spec(layout, 1, training=True))
  empty = {k: tf.zeros(tf.concat([[size], s.shape[1:]], 0), tf.as_dtype(s.dtype))
           for k, s in spec.items() if k.startswith(batch_lib.EVAL_ONLY_PART + "/")}
  return {**fields, **empty}


def _options(threadpool_size: int | None) -> tf.data.Options:
  options = tf.data.Options()
  options.deterministic = True
  options.threading.private_threadpool_size = threadpool_size or max(2, min(8, os.cpu_count() or 2))
  options.threading.max_intra_op_parallelism = 1
  options.autotune.ram_budget = 2 * 1024**3
  return options


def _pad_batch(fields: dict[str, tf.Tensor], size: int) -> dict[str, tf.Tensor]:
  """Pads every field along axis 0 to `size` rows (zeros/False: padding rows are invalid)."""
  out = {}
  for k, v in fields.items():
    pad = size - tf.shape(v)[0]
    paddings = tf.concat([[[0, pad]], tf.zeros([tf.rank(v) - 1, 2], tf.int32)], axis=0)
    padded = tf.pad(v, paddings)
    padded.set_shape([size] + v.shape[1:].as_list())
    out[k] = padded
  return out


@contextlib.contextmanager
def _errors_explained(files: Sequence[str], data_config, layout: batch_lib.BatchLayout,
                      sidecar_dir: str | None,
                      source: str) -> Iterator[None]:
  """Turns tf.data's errors from reading `files` into ones that name the file, record or fix."""
  try:
    yield
  except tf.errors.UnknownError as e:  # raised inside a reader generator (skip_corrupt)
    found = re.search(r"CorruptRecordError: (.*?)(?:\n|$)", str(e))
    if found:
      raise records_lib.CorruptRecordError(found.group(1)) from None
    raise
  except tf.errors.DataLossError:  # tf.data's reader: it does not say which file
    records_lib.locate_corrupt_record(files)
    raise
  except tf.errors.InvalidArgumentError as e:
    if EMPTY_EPOCH_MESSAGE in str(e):
      raise ValueError(f"{EMPTY_EPOCH_MESSAGE}: {_files_text(list(files))} are empty, or "
                       "every record was skipped as corrupt (python -m pnf_jax.data.inspect "
                       "lists them)") from None
    if source == "tfds":
      raise ValueError(f"a record of data.tfds_dir={data_config.tfds_dir!r} does not decode "
                       f"({str(e).splitlines()[0]}): build the dataset again") from None
    if source == "preprocessed":
      raise ValueError(f"a preprocessed file in {data_config.preprocessed_dir!r} does not "
                       f"decode ({str(e).splitlines()[0]}): delete it to build it "
                       "again") from None
    if "sidecar" in str(e) or "mllm/" in str(e):
      raise ValueError(f"MLLM sidecars in {sidecar_dir!r} do not match the shards (records, "
                       f"order, or multi-hot widths, expected D_a={layout.agent_multihot_dim} "
                       f"and D_s={layout.scene_multihot_dim}): {str(e).splitlines()[0]}"
                       ) from None
    records_lib.diagnose_schema(files, data_config.num_roadgraph_samples, layout.timing)
    raise


def _chunks_by_file(files: Sequence[str], data_config, layout: batch_lib.BatchLayout, *,
                    sidecar_dir: str | None, stats: records_lib.PipelineStats,
                    training: bool = True) -> tf.data.Dataset:
  """(file index, (fields, counters) of a chunk of that file's scenarios): one file after
  another, in record order, so that a file's chunks arrive together and in order;
  `training`: the training fields (empty tracks)."""
  read_file, to_fields = _scenario_reader(list(files), data_config, layout, training=training,
                                          sidecar_dir=sidecar_dir, stats=stats,
                                          source="raw")

  @_graph_function
  def file_chunks(index):
    chunks = read_file(index).batch(data_config.parse_batch_size)
    return chunks.map(lambda *records: (index, records))

  return (tf.data.Dataset.range(len(files)).flat_map(file_chunks)
          .map(_graph_function(lambda index, records: (index, to_fields(*records))),
               num_parallel_calls=_num_calls(data_config), deterministic=True)
          .with_options(_options(None)))


def shard_scenarios(shard: str, data_config, layout: batch_lib.BatchLayout, *, training: bool,
                    sidecar_dir: str | None, stats: records_lib.PipelineStats | None = None
                    ) -> Iterator[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
  """(flat Batch fields, counters) of each scenario of `shard`, in record order, each field
  without the batch axis: what the pipeline's batches hold of them (parsed, transformed,
  sidecar joined; `training`: with empty tracks). The TFDS builder's examples
  (pnf_jax/data/tfds)."""
  stats = stats if stats is not None else records_lib.PipelineStats()
  chunks = _chunks_by_file([shard], data_config, layout, sidecar_dir=sidecar_dir, stats=stats,
                           training=training).as_numpy_iterator()
  while True:
    with _errors_explained([shard], data_config, layout, sidecar_dir, source="raw"):
      chunk = next(chunks, None)
    if chunk is None:
      return
    _, (fields, counters) = chunk
    for i in range(len(fields["scenario_valid"])):
      yield ({k: v[i] for k, v in fields.items()}, {k: v[i] for k, v in counters.items()})


def preprocess_shards(files: Sequence[str], data_config, layout: batch_lib.BatchLayout, *,
                      sidecar_dir: str | None, stats: records_lib.PipelineStats) -> tuple[list[str], int]:
  """(the preprocessed files of training shards `files`, their record count), building each
  one that is missing or stale (see preprocessed.py) from its shard and sidecar, all of them
  in one tf.data pass.

  The corrupt records each shard's build skipped (under skip_corrupt) are added to `stats`.
  """
  folder = preprocessed_lib.format_folder(layout, data_config)
  paths, manifests, stale = [], [], []  # manifests: each file's, or the identities to build it
  for shard in files:
    path = preprocessed_lib.shard_path(shard, data_config.preprocessed_dir, folder)
    identities = dict(source=records_lib.file_identity(shard),
                      sidecar=records_lib.file_identity(_sidecar_file(shard, sidecar_dir)) if sidecar_dir
                      else "")
    manifest, reason = preprocessed_lib.usable_manifest(path, **identities)
    if reason:
      stale.append(len(paths))
      tf.get_logger().info("Preprocessing training shard %s (%s) into %s", shard, reason, path)
    paths.append(path)
    manifests.append(manifest or identities)
  if stale:
    built = records_lib.PipelineStats()
    sources = [files[k] for k in stale]
    chunks = _chunks_by_file(sources, data_config, layout, sidecar_dir=sidecar_dir,
                             stats=built).as_numpy_iterator()

    def build(k, rows):  # the manifest is made once shard k is read: its skipped records known
      corrupt = lambda: [m for m in built.corrupt_files if m.startswith(f"{files[k]}: ")]
      packed = {}
      if data_config.get("pack_targets"):
        rows = preprocessed_lib.pack_targets(rows, packed)
      manifests[k] = preprocessed_lib.write(
          paths[k], rows, layout,
          lambda: {**manifests[k], "corrupt": corrupt(), **({"packed": packed} if packed else {})})

    with _errors_explained(sources, data_config, layout, sidecar_dir, source="raw"):
      for index, group in itertools.groupby(chunks, key=lambda item: int(item[0])):
        build(stale[index], (fields for _, fields in group))
    for k in stale:  # a shard with no records (none, or a corrupt first one) still gets a file
      if "records" not in manifests[k]:
        build(k, ())
  for manifest in manifests:
    stats.corrupt_records += len(manifest["corrupt"])
    stats.corrupt_files.extend(manifest["corrupt"])
  return paths, sum(manifest["records"] for manifest in manifests)


def iterate_batches(files: str | Sequence[str], data_config, layout: batch_lib.BatchLayout, *,
                    training: bool, seed: int, start_batch: int = 0, process_index: int = 0,
                    process_count: int = 1, sidecar_dir: str | None = None,
                    stats: records_lib.PipelineStats | None = None
                    ) -> Iterator[batch_lib.Batch]:
  """numpy `Batch`es for this process (see `build_dataset`); `stats` is updated as it goes.

  files: shards, or `tfds:<split>`, that split of `data_config.tfds_dir` (its train split's
  scenarios carry no tracks)."""
  stats = stats if stats is not None else records_lib.PipelineStats()
  source, records_per_epoch = "raw", None
  # "rows": every process reads every file and keeps its rows of each global batch.
  by_rows = training and process_count > 1 and data_config.get("process_sharding") == "rows"
  if training and data_config.get("process_sharding", "files") not in PROCESS_SHARDINGS:
    raise ValueError(f"data.process_sharding={data_config.process_sharding!r}: expected one "
                     f"of {PROCESS_SHARDINGS}")
  shard = (lambda f: list(f)) if by_rows else (
      lambda f: process_files(f, process_index, process_count))
  tfds_split = tfds_reader.split_of(files)
  if tfds_split:
    dataset = tfds_dir(data_config)
    all_files, lengths = tfds_reader.split_files(dataset, tfds_split)
    tfds_reader.check_layout(dataset, layout)
    mine = shard(all_files)
    records_per_epoch = sum(lengths if by_rows else lengths[process_index::process_count])
    source, sidecar_dir = "tfds", None  # the examples hold the sidecars' multi-hots
  else:
    all_files = files_lib.list_shards(files) if isinstance(files, str) else list(files)
    if not data_config.num_roadgraph_samples:  # 0: the first record says
      resolve_roadgraph_samples(data_config, all_files)
    mine = shard(all_files)
    records_lib.check_first_record(mine[0], data_config.num_roadgraph_samples,
                                   data_config.skip_corrupt, layout.timing)
  if training and data_config.get("pack_targets") and not (
      data_config.preprocessed_dir and source == "raw"):
    raise ValueError("data.pack_targets packs the targets of preprocessed training files: set "
                     "data.preprocessed_dir (raw shards, not tfds:<split>)")
  if training and data_config.preprocessed_dir and source == "raw":
    mine, records_per_epoch = preprocess_shards(mine, data_config, layout,
                                                sidecar_dir=sidecar_dir, stats=stats)
    source, sidecar_dir = "preprocessed", None  # the files hold the sidecars' multi-hots
  ds = build_dataset(mine, data_config, layout, training=training, seed=seed,
                     start_batch=start_batch, sidecar_dir=sidecar_dir, stats=stats,
                     records_per_epoch=records_per_epoch, source=source,
                     row_shard=(process_index, process_count) if by_rows else None)
  iterator = ds.as_numpy_iterator()
  while True:
    with _errors_explained(mine, data_config, layout, sidecar_dir, source):
      element = next(iterator, None)
    if element is None:
      return
    fields, counters = element
    valid_rows = fields["scenario_valid"]
    real_rows = fields["scenario_id"].any(axis=-1)  # eval padding rows have an empty id
    stats.records_read += int(real_rows.sum())
    stats.scenarios_without_target += int((real_rows & ~valid_rows).sum())
    stats.nonfinite_states += int(counters["nonfinite_states"].sum())
    yield batch_lib.unflatten(fields)
