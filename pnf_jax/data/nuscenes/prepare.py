"""`data.dataset = "nuscenes"`: a nuScenes tree -> the converted shards a run reads.

Each split the run needs is converted once (convert.py) into `data.nuscenes_converted_dir`
(default: under $PNF_JAX_CACHE, keyed by the tree's path, version and the conversion
settings) and reused while its `<split>.settings.json` matches: the converter version, the
settings, and the size and mtime of every table, the split file and the map expansions. The
devkit is loaded only when a split must be (re)converted.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os

from pnf_jax.data import paths, records
from pnf_jax.data.nuscenes import convert
from pnf_jax.data.nuscenes import tree as tree_lib


def settings_of(data_config) -> dict:
  """What a converted split depends on, besides the tree's files."""
  return {"converter_version": convert.CONVERTER_VERSION,
          "root": os.path.abspath(os.path.expanduser(data_config.nuscenes_root)),
          "version": data_config.nuscenes_version,
          "targets_per_record": int(data_config.num_targets),
          "num_roadgraph_samples": int(data_config.num_roadgraph_samples),
          "map_radius_m": float(data_config.nuscenes_map_radius_m)}


def converted_dir(data_config) -> str:
  if data_config.nuscenes_converted_dir:
    return os.path.expanduser(data_config.nuscenes_converted_dir)
  digest = hashlib.sha256(json.dumps(settings_of(data_config), sort_keys=True).encode())
  return os.path.join(paths.cache_dir(), "nuscenes",
                      f"{data_config.nuscenes_version}-{digest.hexdigest()[:12]}")


def _tree_files(root: str, version: str) -> list[str]:
  """The identity of each file of the tree that a conversion reads (the camera images are
  read later, by annotation, and are not part of a record)."""
  files = [os.path.join(root, version, f"{t}.json") for t in tree_lib.TABLES]
  files += [os.path.join(root, tree_lib.SPLIT_FILE)]
  files += sorted(glob.glob(os.path.join(root, "maps", "expansion", "*.json")))
  # A missing file is left out here: open_tree names it when the split is converted.
  return [records.file_identity(f) for f in files if os.path.isfile(f)]


def _shards(out_dir: str, split: str) -> list[str]:
  return sorted(p for p in glob.glob(os.path.join(out_dir, f"{split}.tfrecord-*"))
                if paths.is_shard_name(p))


def prepare(data_config, progress: bool = True) -> dict[str, str]:
  """Converts what is missing or stale; returns {"train_files", "eval_files", "test_files"}
  (comma lists of shards; "" for a split the run has none of)."""
  if not data_config.nuscenes_root:
    raise ValueError("data.dataset=nuscenes needs data.nuscenes_root: the folder holding "
                     f"{data_config.nuscenes_version}/ and maps/ (WORKSPACE.md)")
  train, validation, test = tree_lib.splits_of(
      data_config.nuscenes_version, *(data_config.nuscenes_splits.split(",") + ["", "", ""])[:3])
  out_dir = converted_dir(data_config)
  settings = settings_of(data_config)
  settings["tree_files"] = _tree_files(settings["root"], settings["version"])
  converter = None
  files = {}
  for key, split in (("train_files", train), ("eval_files", validation), ("test_files", test)):
    if not split:
      files[key] = ""
      continue
    done_path = os.path.join(out_dir, f"{split}.settings.json")
    done = None
    try:
      with open(done_path) as f:
        done = json.load(f)
    except (OSError, ValueError):
      pass  # none, or a damaged one: the split is converted again
    if done is None or {k: done.get(k) for k in settings} != settings or \
        len(_shards(out_dir, split)) != done.get("shards"):
      if converter is None:
        tree = tree_lib.open_tree(settings["root"], settings["version"])
        converter = convert.SplitConverter(
            tree, targets_per_record=settings["targets_per_record"],
            num_roadgraph_samples=settings["num_roadgraph_samples"],
            map_radius_m=settings["map_radius_m"])
      for stale in glob.glob(os.path.join(out_dir, f"{split}.tfrecord-*")):
        os.remove(stale)  # shards, the files beside them, a killed conversion's leftovers
      converter.write_split(split, out_dir, num_shards=data_config.nuscenes_num_shards,
                            settings=settings, progress=progress)
    files[key] = ",".join(_shards(out_dir, split))
  return files


def point_config_at_converted(config, progress: bool = True) -> None:
  """Sets config.data.train/eval/test_files to the converted shards of the nuScenes tree,
  data.preprocessed_dir beside them when none is set, and the camera log of
  `mllm.images=camera` to their rigs when none is set."""
  config.data.update(prepare(config.data, progress=progress))
  if not config.data.preprocessed_dir:  # the devkit's work and the transform, both done once
    config.data.preprocessed_dir = os.path.join(converted_dir(config.data), "preprocessed")
  if "mllm" in config and not config.mllm.camera.log_dir:
    config.mllm.camera.log_dir = os.path.join(converted_dir(config.data), "cameras")
