r"""Wayformer + Plug-and-Forecast on the nuScenes prediction challenge.

  python -m pnf_jax.main --config=configs/nuscenes_wayformer.py --workdir=/tmp/pnf_nus \
    --config.data.nuscenes_root=/data/nuscenes --config.data.nuscenes_version=v1.0-trainval \
    --config.data.sidecar_dir=/data/nuscenes/sidecars/gemini_k0

The tree is converted once into WOMD-format records at 2 Hz (pnf_jax/data/nuscenes): 2 s of
history, 6 s of future. Splits (`data.nuscenes_splits`, "train,validation,test"; "" = the
version's): v1.0-trainval trains on "train", chooses on "train_val" and reports "val";
v1.0-mini trains on "mini_train" and evaluates on "mini_val". Evaluation scores K = 1, 5, 10
as the devkit does and writes the challenge JSON and the paper's table under workdir/eval.

+PnF reads the sidecars of `data.sidecar_dir` (tools/annotate.py with a real backend and
`--mllm.images=camera`); left empty, the run makes and reads the simulated backend's answers
from the annotators' labels once (pnf_jax/train/sidecars.py), and its tables say so.

Variants are those of configs/womd_wayformer.py (baseline, gain=, groups=, no_G, preset=,
tiny) but demo: there is no synthetic nuScenes.
"""

from __future__ import annotations

from ml_collections import config_dict

from pnf_jax import config_args

# The WOMD config is the base; this file changes the data, the mode count and the ranking.
_WOMD = config_args.sibling_config(__file__, "womd_wayformer.py")


def get_config(arg: str = "") -> config_dict.ConfigDict:
  """The experiment config of variant `arg` (see the module docstring)."""
  if config_args.has_flag(arg, "demo"):
    raise ValueError("configs/nuscenes_wayformer.py has no demo variant (there is no synthetic "
                     "nuScenes): set --config.data.nuscenes_root")
  config = _WOMD.get_config(arg)
  d = config.data
  d.dataset = "nuscenes"
  d.nuscenes_root = ""  # the folder holding v1.0-*/, maps/ and samples/ (WORKSPACE.md)
  d.nuscenes_version = "v1.0-trainval"
  d.nuscenes_splits = ""  # "train,validation,test" challenge splits; "" = the version's
  d.nuscenes_converted_dir = ""  # "" = under $PNF_JAX_CACHE/nuscenes, keyed by the settings
  d.nuscenes_map_radius_m = 100.0  # map elements kept around the ego
  d.nuscenes_num_shards = 8
  d.num_roadgraph_samples = 20000  # what the converter writes into each record
  # Challenge instances per record: a sample has a few (a sample with more is written as
  # several records). Training rows are packed, every slot an example (data.pack_targets), from
  # preprocessed files ("" = beside the converted shards).
  d.num_targets = 4 if d.num_targets > 2 else d.num_targets
  d.pack_targets = True
  # The challenge scores up to 25 modes at K = 1, 5 and 10.
  config.model.aggregation.num_output_modes = min(10, config.model.decoder.num_modes)
  config.checkpoint.best_metric = "minADE_5"
  return config

