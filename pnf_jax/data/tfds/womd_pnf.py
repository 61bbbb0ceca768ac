r"""`womd_pnf`: WOMD-format shards (and MLLM sidecars) -> the pipeline's scenarios, on Beam.

Each example is one scenario as the input pipeline makes it (parsed, transformed into the
layout's target frames, the sidecar's multi-hots joined): the Batch's flat fields
(`batch.flatten` names, without the batch axis) and the transform's counters. The train split
holds the training fields (no tracks); validation and test also every agent's track, which the
metrics read. Examples are kept in shard then record order (`disable_shuffling`: a build is
deterministic whatever the runner); training shuffles them as it shuffles raw shards.

  tfds build womd_pnf --imports=pnf_jax.data.tfds.womd_pnf --config=demo_mllm \
    --manual_dir=SHARDS --data_dir=OUT \
    --beam_pipeline_options=direct_num_workers=2,direct_running_mode=multi_processing

SHARDS holds the splits' shards (`training/`, `validation/`, `testing/` for WOMD's configs; the
synthetic generator's `train.tfrecord-*`, ... for `demo` and `tiny`), any of them, and for the
`*_mllm` configs their sidecars in `sidecars/` (tools/annotate.py). A JSON `--config` sets any
field of `WomdPnfConfig`, e.g. `--config='{"name": "demo_mllm_k1", "layout": "demo", "mllm":
true, "sidecar_dir": "sidecars_k1"}'`. On a cluster, `--beam_pipeline_options` names the runner
(`runner=DataflowRunner,project=...,region=...,temp_location=gs://...`, or Flink / Spark);
WORKSPACE.md has the recipe. A run reads the built folder's splits with `data.tfds_dir=OUT/
womd_pnf/<config>/1.1.0` and `data.train_files=tfds:train` (`eval_files=tfds:validation`,
`test_files=tfds:test`).
"""

from __future__ import annotations

import dataclasses
import os

import ml_collections
import numpy as np
import tensorflow_datasets as tfds

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import files as files_lib
from pnf_jax.data import pipeline
from pnf_jax.data.tfds import reader

# The scenario sizes of configs/womd_wayformer.py's default, `demo` and `tiny` variants
# (tests/data/test_tfds.py holds them equal).
LAYOUTS = {
    "womd": dict(num_targets=8, num_agents=32, num_polylines=256, points_per_polyline=20),
    "demo": dict(num_targets=4, num_agents=16, num_polylines=64, points_per_polyline=10),
    "tiny": dict(num_targets=2, num_agents=8, num_polylines=16, points_per_polyline=4),
}
# Each split's shards in the manual folder: WOMD's tf_example folders, or the synthetic
# generator's file names.
SPLIT_FILES = {
    "womd": {"train": "training/*", "validation": "validation/*", "test": "testing/*"},
    "synthetic": {"train": "train.tfrecord-*", "validation": "validation.tfrecord-*",
                  "test": "testing.tfrecord-*"},
}
# A key per example that sorts as shard index, then record index.
_RECORDS_PER_SHARD = 10**7
# The vocabulary's multi-hot widths (D_a, D_s), `pnf_jax.mllm.vocab`'s (which `data` does not
# import; tests/data/test_tfds.py holds them equal).
MLLM_WIDTHS = (80, 20)
COUNTERS_PART = reader.COUNTERS_PART


@dataclasses.dataclass(eq=False)
class WomdPnfConfig(tfds.core.BuilderConfig):
  """What a build reads and how its scenarios are laid out.

  layout: a key of LAYOUTS (the training config's data sizes).
  mllm: join the sidecars' multi-hots (a +PnF run's input); else the baseline's, none.
  files: a key of SPLIT_FILES, how the manual folder names each split's shards.
  sidecar_dir: the sidecars' folder, relative to the manual folder (mllm only).
  dataset: the records' timing (`womd_spec.TIMINGS`).
  num_roadgraph_samples: per record; 0 reads it from the first record (20000 or 30000).
  agent_multihot_dim / scene_multihot_dim: the sidecars' widths (mllm only; 0: the
    vocabulary's, MLLM_WIDTHS).
  """
  layout: str = "womd"
  mllm: bool = False
  files: str = "womd"
  sidecar_dir: str = "sidecars"
  dataset: str = "womd"
  num_roadgraph_samples: int = 0
  agent_multihot_dim: int = 0
  scene_multihot_dim: int = 0


def _configs() -> list[WomdPnfConfig]:
  out = []
  for layout in LAYOUTS:
    for mllm in (False, True):
      out.append(WomdPnfConfig(
          name=layout + ("_mllm" if mllm else ""), layout=layout, mllm=mllm,
          files="womd" if layout == "womd" else "synthetic",
          description=f"the {layout} layout" + (", MLLM multi-hots from the sidecars" if mllm
                                                else ", no MLLM answers (baseline)")))
  return out


def multihot_dims(config: WomdPnfConfig) -> tuple[int, int]:
  """(D_a, D_s) of the examples' multi-hots: (0, 0) without MLLM answers."""
  if not config.mllm:
    return 0, 0
  return (config.agent_multihot_dim or MLLM_WIDTHS[0], config.scene_multihot_dim or MLLM_WIDTHS[1])


def data_config(config: WomdPnfConfig) -> ml_collections.ConfigDict:
  """The data config the pipeline reads the shards with."""
  if config.layout not in LAYOUTS:
    raise ValueError(f"womd_pnf config {config.name}: layout {config.layout!r}; expected one "
                     f"of {sorted(LAYOUTS)}")
  return ml_collections.ConfigDict(dict(
      dataset=config.dataset, num_roadgraph_samples=config.num_roadgraph_samples,
      skip_corrupt=False, parse_batch_size=8, num_parallel_calls=-1, **LAYOUTS[config.layout]))


def layout_of(config: WomdPnfConfig) -> batch_lib.BatchLayout:
  return pipeline.layout_from_config(data_config(config), multihot_dims(config))


def features(layout: batch_lib.BatchLayout) -> tfds.features.FeaturesDict:
  """Every Batch field of one scenario (`reader.stored_fields`), raw bytes (no upcast: a batch
  decodes with one `decode_raw` per field); the tracks of any number of agents (none in the
  train split)."""
  nested: dict = {}
  for name, shape, dtype in reader.stored_fields(layout, training=False):
    feature = tfds.features.Tensor(shape=tuple(None if n == -1 else n for n in shape),
                                   dtype=dtype, encoding=tfds.features.Encoding.BYTES)
    part, _, field = name.partition("/")
    if field:
      nested.setdefault(part, {})[field] = feature
    else:
      nested[part] = feature
  nested[COUNTERS_PART] = {name: tfds.features.Tensor(
      shape=shape, dtype=dtype, encoding=tfds.features.Encoding.BYTES)
                           for name, shape, dtype in batch_lib.COUNTERS}
  return tfds.features.FeaturesDict(nested)


def _nested(fields: dict[str, np.ndarray], counters: dict[str, np.ndarray]) -> dict:
  out: dict = {COUNTERS_PART: {name: np.asarray(counters[name], dtype)
                               for name, _, dtype in batch_lib.COUNTERS}}
  for name, value in fields.items():
    part, _, field = name.partition("/")
    if field:
      out.setdefault(part, {})[field] = value
    else:
      out[part] = value
  return out


def shard_examples(item: tuple[int, str], config: WomdPnfConfig, sidecar_dir: str | None,
                   training: bool):
  """(key, example) of every scenario of shard `item` = (its index in the split, path)."""
  index, shard = item
  data = data_config(config)
  pipeline.resolve_roadgraph_samples(data, [shard])
  for k, (fields, counters) in enumerate(pipeline.shard_scenarios(
      shard, data, layout_of(config), training=training, sidecar_dir=sidecar_dir)):
    yield index * _RECORDS_PER_SHARD + k, _nested(fields, counters)


class WomdPnf(tfds.core.GeneratorBasedBuilder):
  """The pipeline's scenarios of WOMD-format shards, per split (see the module docstring)."""

  VERSION = tfds.core.Version("1.1.0")
  RELEASE_NOTES = {"1.0.0": "The Batch fields of pnf_jax's layouts, per scenario.",
                   "1.1.0": "mllm/scene_multihot per target [T, D_s], as the Batch holds it."}
  BUILDER_CONFIGS = _configs()
  builder_config_cls = WomdPnfConfig
  MANUAL_DOWNLOAD_INSTRUCTIONS = (
      "Point --manual_dir at the folder of the shards: WOMD's training/, validation/ and "
      "testing/ tf_example folders (the womd configs), or the synthetic generator's "
      "train.tfrecord-*, validation.tfrecord-*, testing.tfrecord-* (demo, tiny); the *_mllm "
      "configs also need their sidecars in sidecars/ (tools/annotate.py).")

  def _info(self) -> tfds.core.DatasetInfo:
    return self.dataset_info_from_configs(
        description="WOMD-format scenarios as pnf_jax's input pipeline makes them.",
        features=features(layout_of(self.builder_config)), disable_shuffling=True,
        homepage="https://waymo.com/open/data/motion/")

  def _split_generators(self, dl_manager: tfds.download.DownloadManager):
    config = self.builder_config
    manual = os.fspath(dl_manager.manual_dir)
    if config.files not in SPLIT_FILES:
      raise ValueError(f"womd_pnf config {config.name}: files {config.files!r}; expected "
                       f"one of {sorted(SPLIT_FILES)}")
    sidecar_dir = os.path.join(manual, config.sidecar_dir) if config.mllm else None
    splits = {}
    for split, pattern in SPLIT_FILES[config.files].items():
      try:
        shards = files_lib.list_shards(os.path.join(manual, pattern))
      except FileNotFoundError:
        continue
      splits[split] = self._generate_examples(shards, sidecar_dir, split == "train")
    if not splits:
      raise FileNotFoundError(
          f"no shards in {manual} for config {config.name}: expected "
          + ", ".join(SPLIT_FILES[config.files].values()))
    return splits

  def _generate_examples(self, shards: list[str], sidecar_dir: str | None, training: bool):
    beam = tfds.core.lazy_imports.apache_beam
    # Reshuffle spreads the shards over the workers; the keys restore their order.
    return (beam.Create(list(enumerate(shards))) | beam.Reshuffle()
            | beam.FlatMap(shard_examples, config=self.builder_config,
                           sidecar_dir=sidecar_dir, training=training))

