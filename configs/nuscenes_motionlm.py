r"""MotionLM + Plug-and-Forecast on the nuScenes prediction challenge.

  python -m pnf_jax.main --config=configs/nuscenes_motionlm.py --workdir=/tmp/pnf_nus_mlm \
    --config.data.nuscenes_root=/data/nuscenes --config.data.nuscenes_version=v1.0-trainval

configs/nuscenes_wayformer.py's data, splits, evaluation and PnF, with MotionLM's decoder
(configs/womd_motionlm.py says what it is): 12 tokens over the 6 s future at nuScenes' own
2 Hz, rollouts aggregated into the challenge's 10 modes. Variants are the Wayformer config's.
"""

from __future__ import annotations

from ml_collections import config_dict

from pnf_jax import config_args
from pnf_jax.models import presets

_NUSCENES = config_args.sibling_config(__file__, "nuscenes_wayformer.py")


def get_config(arg: str = "") -> config_dict.ConfigDict:
  """The experiment config of variant `arg` (see the module docstring)."""
  config = _NUSCENES.get_config(arg)
  config.model = presets.as_motionlm(config.model)
  # The challenge scores K = 1, 5 and 10; rollouts are not limited as Wayformer's queries are.
  config.model.aggregation.num_output_modes = 10
  if config_args.has_flag(arg, "tiny"):
    config.model.motionlm.num_layers = 1
    config.model.motionlm.num_rollouts = 2 * config.model.aggregation.num_output_modes
  return config
