r"""MotionLM + Plug-and-Forecast on the Waymo Open Motion Dataset.

  python -m pnf_jax.main --config=configs/womd_motionlm.py --workdir=/tmp/pnf_mlm \
    --config.data.train_files='/data/womd/training/training_tfexample.tfrecord-*' \
    --config.data.eval_files='/data/womd/validation/validation_tfexample.tfrecord-*' \
    --config.data.sidecar_dir=/data/womd/sidecars/gemini_k0

The encoder, data, PnF and training settings are configs/womd_wayformer.py's; the decoder is
MotionLM's (`config.model.motionlm`, pnf_jax/models/motionlm.py): motion tokens at 2 Hz on a
13 x 13 grid, a causal transformer, rollouts sampled at evaluation and aggregated into 6 modes.
On WOMD's interactive split (its two tracks_to_predict are the interacting pair) add
`--config.model.motionlm.joint_pairs=True --config.data.num_targets=2`: the pair is decoded
jointly and each agent scored on the marginal metrics (the joint metrics are not computed).
With no data configured, `pnf_jax.main` runs the same synthetic demo as the Wayformer config
(baseline vs +PnF) with this file's `demo` variant.

Variants are configs/womd_wayformer.py's (baseline, gain=, groups=, no_G, delay=, preset=,
demo, tiny).
"""

from __future__ import annotations

from ml_collections import config_dict

from pnf_jax import config_args
from pnf_jax.models import presets

_WOMD = config_args.sibling_config(__file__, "womd_wayformer.py")


def get_config(arg: str = "") -> config_dict.ConfigDict:
  """The experiment config of variant `arg` (see the module docstring)."""
  config = _WOMD.get_config(arg)
  config.model = presets.as_motionlm(config.model)
  m = config.model.motionlm
  if config_args.has_flag(arg, "demo"):
    # The demo's encoder and run length; a decoder of its size, and enough rollouts per target
    # for six modes in minutes on a laptop CPU.
    m.num_layers, m.num_rollouts = 2, 32
  if config_args.has_flag(arg, "tiny"):
    m.num_layers, m.num_rollouts = 1, 8
  return config
