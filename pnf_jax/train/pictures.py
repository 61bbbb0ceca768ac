"""Scene pictures of an evaluation pass: the first few scenarios of its split, drawn.

Every evaluation pass draws the first `config.logging.eval_pictures` scenarios of its split
(the same ones each time: the split is read in order) into `workdir/viz/<tag>_<step>/` as PNGs
and into TensorBoard (tag `<tag>/scenes`); `scene_compare` draws chosen scenes of saved runs.
"""

from __future__ import annotations

import os
import re
from typing import Iterable

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.batch import Batch
from pnf_jax.mllm.images import bev, codec
from pnf_jax.train import run_files
from pnf_jax.viz import scene as scene_lib


def file_name(scenario_id: str) -> str:
  """The PNG's name of a scenario."""
  return re.sub(r"[^A-Za-z0-9_.-]", "_", scenario_id) + ".png"


def pictures_of(host_batch: Batch, trajectories: np.ndarray, scores: np.ndarray,
                 timing: womd_spec.Timing, wanted) -> Iterable[scene_lib.ScenePicture]:
  """The pictures of the batch's rows that `wanted(scenario_id)` accepts (real rows with a
  target only)."""
  for b, scenario_id in enumerate(host_batch.scenario_ids()):
    if (host_batch.scenario_valid[b] and np.asarray(host_batch.targets.valid[b]).any()
        and wanted(scenario_id)):
      yield scene_lib.from_batch(host_batch, b, trajectories, scores, timing)


class EvalPictures:
  """Collects the first `count` scenarios of an evaluation pass, drawn."""

  def __init__(self, count: int, timing: womd_spec.Timing,
               settings: bev.BevSettings = bev.BevSettings()):
    self.count, self.timing, self.settings = count, timing, settings
    self.images: list[tuple[str, np.ndarray]] = []

  @property
  def full(self) -> bool:
    return len(self.images) >= self.count

  def add(self, host_batch: Batch, trajectories: np.ndarray, scores: np.ndarray) -> None:
    """A batch (this process's rows) and the model's output for it, target frames."""
    for picture in pictures_of(host_batch, trajectories, scores, self.timing,
                                lambda _: not self.full):
      self.images.append((picture.scenario_id, scene_lib.draw_scene(picture, self.settings)))
      if self.full:
        return

  def save(self, folder: str) -> list[bytes]:
    """Writes the PNGs into `folder`; returns their bytes (for TensorBoard)."""
    pngs = []
    for scenario_id, rgb in self.images:
      png = codec.encode_png(rgb, compress_level=6)
      run_files.write(os.path.join(folder, file_name(scenario_id)), png)
      pngs.append(png)
    return pngs
