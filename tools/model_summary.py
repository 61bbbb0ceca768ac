"""Prints a model's parameter table per module and a final `total_params=N pnf_params=M` line.

  python tools/model_summary.py --config=configs/womd_wayformer.py
  python tools/model_summary.py --config=configs/womd_motionlm.py   # the MotionLM decoder
  python tools/model_summary.py --preset=unitraj_parity   # a preset with its default layout

With --config the layout is the run's (`pnf_jax.train.train.batch_layout`).
Nothing is initialised (jax.eval_shape), so even large models print in seconds.
"""

from __future__ import annotations

from absl import app, flags
from ml_collections import config_flags

from pnf_jax import cli
from pnf_jax.mllm import vocab
from pnf_jax.models import presets, summary
from pnf_jax.train import train

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.",
                                          lock_config=True)
_PRESET = flags.DEFINE_enum("preset", None, presets.PRESETS,
                            "Summarise a model preset with its default layout instead.")
_DEPTH = flags.DEFINE_integer("depth", 2, "Module path components per table row.")


@cli.user_errors_as_one_line("model_summary")
def main(argv):
  del argv
  if (_CONFIG.value is None) == (_PRESET.value is None):
    raise app.UsageError("give exactly one of --config or --preset")
  if _PRESET.value is not None:
    model_config = presets.get_model_config(_PRESET.value)
    layout = summary.preset_layout(_PRESET.value,
                                   vocab.multihot_dims(model_config.pnf.enabled))
  else:
    config = _CONFIG.value
    model_config = config.model
    layout = train.batch_layout(config)
  model = summary.abstract_model(model_config, layout)
  print(f"layout: {layout}")
  print(summary.format_table(model, _DEPTH.value))


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("model_summary"))
