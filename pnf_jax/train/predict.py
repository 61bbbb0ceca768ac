"""The predictions file written by `python -m pnf_jax.main --mode=predict`.

Format: one numpy `.npz` archive (`np.load(path)`), one row per predicted target (padding
targets and padding scenarios are dropped), in eval-split order:

  scenario_id    [R]          str   WOMD scenario/id
  object_id      [R]          int32 WOMD state/id of the target
  object_type    [R]          int32 WOMD state/type (1 vehicle, 2 pedestrian, 3 cyclist)
  target_slot    [R]          int32 the target's index among the scenario's 128 agent slots
  trajectory     [R,6,80,2]   float32 the 6 predicted modes, GLOBAL frame (m), 10 Hz, the 80
                              future steps (GT indices 11..90); the 2 Hz points of the WOMD
                              metrics are future indices 4, 9, ..., 79 (nuScenes records:
                              [R,K,12,2] at 2 Hz, and gt_* [R,17,...])
  score          [R,6]        float32 mode confidences as the aggregation returns them
  gt_trajectory  [R,91,7]     float32 the target's ground truth, global frame, columns
                              (x, y, length, width, heading, velocity_x, velocity_y)
  gt_valid       [R,91]       bool
  metadata       []           str   JSON: format version, checkpoint step, eval files, the
                              model's parameter count (num_params) and config

With the target's ground truth in the file, per-target metrics (minADE, minFDE, miss rate, mAP
buckets) and per-agent reports such as the hardest-split need no dataset; the overlap rate needs
the other agents' boxes and so the dataset. `read_predictions` loads the file back.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping, Optional

import numpy as np

from pnf_jax.data import frames
from pnf_jax.data.batch import Batch
from pnf_jax.train import run_files

FORMAT_VERSION = "pnf-predictions-1"


@dataclasses.dataclass
class Predictions:
  """The content of a predictions file (see the module docstring for shapes)."""
  scenario_id: np.ndarray
  object_id: np.ndarray
  object_type: np.ndarray
  target_slot: np.ndarray
  trajectory: np.ndarray
  score: np.ndarray
  gt_trajectory: np.ndarray
  gt_valid: np.ndarray
  metadata: dict[str, Any]

  def __len__(self) -> int:
    return len(self.scenario_id)


class PredictionWriter:
  """Collects predictions batch by batch and writes the `.npz` file on `close()`."""

  def __init__(self, path: str, metadata: Optional[Mapping[str, Any]] = None):
    self.path = path
    self._metadata = {"format": FORMAT_VERSION, **dict(metadata or {})}
    self._rows: dict[str, list[np.ndarray]] = {f.name: [] for f in dataclasses.fields(
        Predictions) if f.name != "metadata"}

  def add(self, batch: Batch, trajectories: np.ndarray, scores: np.ndarray) -> None:
    """Adds one batch: `trajectories` [B,T,6,80,2] and `scores` [B,T,6] in the target frame."""
    targets, tracks = batch.targets, batch.tracks
    keep = np.asarray(targets.valid) & np.asarray(batch.scenario_valid)[:, None]
    b, t = np.nonzero(keep)
    slot = np.asarray(targets.slot)[b, t]
    global_xy = frames.to_global(np.asarray(trajectories, np.float32),
                                 np.asarray(targets.frame_origin),
                                 np.asarray(targets.frame_heading), np)
    ids = np.array(batch.scenario_ids(), dtype=object)
    self._rows["scenario_id"].append(ids[b].astype(str))
    self._rows["object_id"].append(np.asarray(tracks.object_id)[b, slot].astype(np.int32))
    self._rows["object_type"].append(np.asarray(tracks.object_type)[b, slot].astype(np.int32))
    self._rows["target_slot"].append(slot.astype(np.int32))
    self._rows["trajectory"].append(global_xy[b, t])
    self._rows["score"].append(np.asarray(scores, np.float32)[b, t])
    self._rows["gt_trajectory"].append(np.asarray(tracks.trajectory)[b, slot])
    self._rows["gt_valid"].append(np.asarray(tracks.valid)[b, slot])

  def close(self) -> None:
    arrays = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in self._rows.items()}
    arrays["metadata"] = np.array(json.dumps(self._metadata, sort_keys=True))
    run_files.save_npz(self.path, lambda f: np.savez_compressed(f, **arrays))

  def __enter__(self) -> "PredictionWriter":
    return self

  def __exit__(self, exc_type, *exc) -> None:
    if exc_type is None:  # a failed run leaves no half-written file
      self.close()


def read_predictions(path: str) -> Predictions:
  """Loads a predictions file.

  Raises:
    ValueError: if the file is not in this format.
  """
  with run_files.load_npz(path, lambda f: np.load(f, allow_pickle=False)) as data:
    if "metadata" not in data:
      raise ValueError(f"{path}: not a pnf_jax predictions file (no metadata)")
    metadata = json.loads(str(data["metadata"]))
    if metadata.get("format") != FORMAT_VERSION:
      raise ValueError(f"{path}: format {metadata.get('format')!r}, expected {FORMAT_VERSION}")
    fields = {f.name: data[f.name] for f in dataclasses.fields(Predictions)
              if f.name != "metadata"}
  return Predictions(metadata=metadata, **fields)
