r"""Draws scenes of a trained run (or two runs side by side) as the models predict them.

  python tools/visualize.py --workdir=RUN --scenario_id=ID[,ID...] --out=DIR
  python tools/visualize.py --workdir=BASE --compare=PNF --worst=5 --out=DIR

Each picture (pnf_jax/viz/scene.py): the map the model saw, the agents with their last second,
the targets outlined and numbered, their ground-truth futures (white) and predicted modes
coloured by time with their probabilities, and the MLLM's answers the model was given. With
--compare, the second run's prediction of the same scene is drawn beside the first's.
--worst=N picks scenes from the runs' latest evaluation records (`--tag`, default eval): alone,
the N scenarios of the highest minADE; with --compare, the N where the second run's minADE fell
most below the first's and the N where it rose most above it. The runs are restored from
their folders (config.json and the checkpoint `--checkpoint`) and read `--files` (default: the
first run's eval split, which the eval records score).
"""

from __future__ import annotations

import os

from absl import app, flags

from pnf_jax import cli

_WORKDIR = flags.DEFINE_string("workdir", None, "A training run's folder.")
_COMPARE = flags.DEFINE_string("compare", "", "A second run's folder, drawn beside the first.")
_IDS = flags.DEFINE_list("scenario_id", [], "Scenario ids to draw.")
_WORST = flags.DEFINE_integer("worst", 0, "Pick N scenes from the evaluation records.")
_OUT = flags.DEFINE_string("out", None, "Folder for the PNGs.")
_FILES = flags.DEFINE_string("files", "", "The split to read (default: the eval split).")
_TAG = flags.DEFINE_string("tag", "eval", "Whose records --worst reads: eval (validation), "
                           "test, evaluate.")
_CHECKPOINT = flags.DEFINE_string("checkpoint", "best", "best, latest or a step.")
flags.mark_flags_as_required(["workdir", "out"])


def _chosen() -> list[tuple[str, str]]:
  """(scenario id, why) of each scene to draw."""
  if bool(_IDS.value) == bool(_WORST.value):
    raise app.UsageError("give exactly one of --scenario_id and --worst")
  from pnf_jax.train import scene_compare  # pylint: disable=g-import-not-at-top
  if _IDS.value:
    return [(s, "asked") for s in _IDS.value]
  n = _WORST.value
  if _COMPARE.value:
    return [(s, f"minADE {d:+.3f} m ({'gained' if d < 0 else 'lost'})")
            for s, d in scene_compare.most_changed(_WORKDIR.value, _COMPARE.value, _TAG.value, n)]
  worst = scene_compare.highest_min_ade(_WORKDIR.value, _TAG.value)[:n]
  return [(s, f"minADE {v:.3f} m") for s, v in worst]


@cli.user_errors_as_one_line("visualize")
def main(argv):
  del argv
  from pnf_jax.train import scene_compare  # pylint: disable=g-import-not-at-top
  chosen = _chosen()
  folders = [_WORKDIR.value] + ([_COMPARE.value] if _COMPARE.value else [])
  names = [os.path.basename(os.path.normpath(f)) for f in folders]
  if len(set(names)) < len(names):  # two folders of one name: their full paths
    names = folders
  runs = dict(zip(names, folders))
  paths = scene_compare.render_runs(runs, [s for s, _ in chosen], _OUT.value,
                                    files=_FILES.value, checkpoint=_CHECKPOINT.value)
  for (scenario_id, why), path in zip(chosen, paths):
    print(f"{path}  {scenario_id}: {why}")


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("visualize"))
