"""Chosen scenes of saved runs, drawn as each run predicts them, side by side.

`render_runs` restores runs from their folders (their `config.json` and a checkpoint),
predicts the wanted scenarios of a split and draws them (`pnf_jax.viz.scene`), the runs side
by side on one picture per scenario: what `tools/visualize.py` and the demo's report use.
`scenario_changes` ranks scenarios by how much one run's minADE differs from another's (from
their evaluations' metric records): the scenes where +PnF gained and lost most.
"""

from __future__ import annotations

import json
import os
from typing import Sequence

import jax
import ml_collections
import numpy as np

from pnf_jax.metrics import womd
from pnf_jax.mllm.images import bev, codec
from pnf_jax.train import parallel
from pnf_jax.train import pictures
from pnf_jax.train import run_files
from pnf_jax.train import train
from pnf_jax.viz import scene as scene_lib


def _tuples(value):
  """JSON lists back to the tuples the config files use."""
  if isinstance(value, dict):
    return {k: _tuples(v) for k, v in value.items()}
  return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def run_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a run was trained with (its `config.json`)."""
  path = os.path.join(workdir, "config.json")
  if not run_files.exists(path):
    raise FileNotFoundError(f"{path} not found: --workdir must be a training run's folder")
  return ml_collections.ConfigDict(_tuples(json.loads(run_files.read(path))))


def per_scenario_min_ade(workdir: str, tag: str) -> dict[str, float]:
  """{scenario id: minADE} of the run's latest `tag` evaluation (`per_scenario`'s mean over
  the step configurations; scenarios without a valid sample left out)."""
  folder = os.path.join(workdir, "eval")
  prefix = f"records_{tag}_"
  files = [f for f in run_files.listdir(folder) if f.startswith(prefix) and f.endswith(".npz")]
  if not files:
    raise FileNotFoundError(f"{folder} has no {prefix}*.npz: evaluate the run first")
  latest = max(files, key=lambda f: int(f[len(prefix):-4]))
  table = run_files.load_npz(os.path.join(folder, latest),
                             womd.MotionMetricsAccumulator.load).per_scenario()
  return {s: float(v) for s, v in zip(table["scenario_id"], table["minADE_mean"])
          if np.isfinite(v)}


def highest_min_ade(workdir: str, tag: str) -> list[tuple[str, float]]:
  """(scenario id, minADE) of the run's latest `tag` evaluation, the highest first."""
  return sorted(per_scenario_min_ade(workdir, tag).items(), key=lambda x: -x[1])


def scenario_changes(workdir: str, other: str, tag: str) -> list[tuple[str, float]]:
  """(scenario id, minADE of `other` minus `workdir`'s) over the scenarios both runs' latest
  `tag` evaluations scored, most improved (most negative) first."""
  base, new = per_scenario_min_ade(workdir, tag), per_scenario_min_ade(other, tag)
  return sorted(((s, new[s] - base[s]) for s in base if s in new), key=lambda x: x[1])


def most_changed(workdir: str, other: str, tag: str, count: int) -> list[tuple[str, float]]:
  """(scenario id, minADE change) of the `count` scenarios whose minADE fell most from
  `workdir` to `other`, then of the `count` where it rose most (none twice: a split of fewer
  than 2 * count scenarios gives each once)."""
  changes = scenario_changes(workdir, other, tag)
  gained = changes[:count]
  return gained + [c for c in changes[::-1][:count] if c not in gained]


def render_runs(workdirs: dict[str, str], scenario_ids: Sequence[str], out_dir: str,
                files: str = "", checkpoint: str = "best",
                settings: bev.BevSettings = bev.BevSettings()) -> list[str]:
  """Draws `scenario_ids` as each run of `workdirs` ({title: run folder}) predicts them, the
  runs side by side, into `out_dir/<scenario id>.png`; returns the paths, in the order asked.

  files: the split to read (default: the first run's eval split); checkpoint: "best",
  "latest" or a step. Batches without a wanted scenario are read but not predicted, and a
  run's read ends at its last wanted scenario.
  """
  wanted = set(scenario_ids)
  drawn: dict[str, list[np.ndarray]] = {s: [] for s in scenario_ids}
  for title, workdir in workdirs.items():
    config = run_config(workdir)
    config.eval.checkpoint = checkpoint
    if files:
      config.data.eval_files = files
    run, state, step = train.restore_for_inference(config, workdir)
    eval_step = train.jit_eval_step(run)
    params = state.eval_params()
    left = set(wanted)  # this run's scenes not drawn yet: the read stops when none are
    with parallel.DevicePrefetcher(train.eval_batches(run), parallel.batch_sharded(run.mesh),
                                   size=1) as stream:
      for host_batch, batch in stream:
        if not left & set(host_batch.scenario_ids()):
          continue
        trajectories, scores = eval_step(params, state.model_state, batch)
        for picture in pictures.pictures_of(host_batch, parallel.to_local(trajectories),
                                            parallel.to_local(scores), run.layout.timing,
                                            left.__contains__):
          drawn[picture.scenario_id].append(scene_lib.draw_scene(
              picture, settings, title=f"{title} (step {step})"))
          left.discard(picture.scenario_id)
        if not left:
          break
  missing = [s for s, images in drawn.items() if len(images) < len(workdirs)]
  if missing:
    raise ValueError(f"scenario(s) {', '.join(missing[:5])} not in the split read "
                     f"({files or 'the eval split'}), or without a target to predict")
  paths = [run_files.write(os.path.join(out_dir, pictures.file_name(s)), codec.encode_png(
      scene_lib.side_by_side(drawn[s]), compress_level=6)) for s in scenario_ids]
  jax.clear_caches()  # the runs' compiled steps are not needed again
  return paths
