"""A batch and its predictions -> nuScenes challenge predictions, scored as the devkit scores.

The model predicts each target's 12 future steps (2 Hz) in its frame; the challenge scores
global-frame modes against `get_future_for_agent(..., in_agent_frame=False)`. The frame
transform runs in float64 on the host and the ground truth is the converter's float64 copy of
the devkit's (`<split>.index.json`), so the metrics are the devkit's on the same JSON.
"""

from __future__ import annotations

import json
import os

import numpy as np

from pnf_jax.data import frames
from pnf_jax.data import files as files_lib
from pnf_jax.data.batch import Batch
from pnf_jax.data.nuscenes import convert
from pnf_jax.metrics import nuscenes as nuscenes_metrics
from pnf_jax.train import run_files

KS = (1, 5, 10)


class ChallengeScorer:
  """Pools the predictions of an evaluation pass over converted nuScenes shards."""

  def __init__(self, files: str, answers_label: str = ""):
    """answers_label: how the MLLM answers the run read were made (the sidecar manifest's
    label, e.g. simulated), printed with the table; "" for none or real answers."""
    self.answers_label = answers_label
    self.index = convert.SplitIndex.of_shards(files_lib.list_shards(files))
    self.accumulator = nuscenes_metrics.PredictionAccumulator()

  def add(self, host_batch: Batch, trajectories, scores) -> None:
    """trajectories [B,T,K,12,2] target frame, scores [B,T,K] (host or device arrays)."""
    t = host_batch.targets
    keep = np.asarray(t.valid) & np.asarray(host_batch.scenario_valid)[:, None]
    if not keep.any():
      return
    glob = frames.to_global(np.asarray(trajectories, np.float64), t.frame_origin,
                            t.frame_heading, np, dtype=np.float64)
    object_id = np.take_along_axis(np.asarray(host_batch.tracks.object_id),
                                   np.maximum(np.asarray(t.slot), 0), axis=1)
    samples = host_batch.scenario_ids()
    rows, cols = np.nonzero(keep)
    tokens = [self.index.token(int(object_id[r, c]), samples[r]) for r, c in zip(rows, cols)]
    missing = [k for k in tokens if k not in self.index.ground_truth]
    if missing:
      raise ValueError(f"{missing[0]}: a target the split index ({self.index.paths}) does not "
                       "list (the shards and their index differ: convert again)")
    truth = np.asarray([self.index.ground_truth[k] for k in tokens], np.float64)
    self.accumulator.add(tokens, glob[rows, cols], np.asarray(scores, np.float64)[rows, cols],
                         truth)

  def metrics(self) -> dict[str, float]:
    """The devkit's metrics at K = 1, 5, 10 with `_stderr`s, `num_predictions` and
    `num_split_instances` (fewer predictions: a partial pass, e.g. eval.max_batches)."""
    flat = self.accumulator.result(KS)
    for devkit, paper in nuscenes_metrics.PAPER_NAMES.items():
      for k in KS:
        flat[f"{paper}_{k}"] = flat[f"{devkit}_{k}"]
    flat["num_predictions"] = float(len(self.accumulator.tokens))
    flat["num_split_instances"] = float(len(self.index.tokens))
    return flat

  def write(self, workdir: str, tag: str, step: int) -> tuple[dict[str, float], dict[str, str]]:
    """Writes `eval/nuscenes_<tag>_<step>.json` (the challenge's format, which the devkit's
    compute_metrics reads), `.npz` (the pooled predictions) and `.md` (the paper's table);
    returns (`metrics()`, the paths)."""
    stem = os.path.join(workdir, "eval", f"nuscenes_{tag}_{step}")
    files = {"json": stem + ".json", "npz": stem + ".npz", "table": stem + ".md"}
    run_files.write(files["json"], json.dumps(self.accumulator.challenge_json()))
    run_files.save_npz(files["npz"], self.accumulator.save)
    metrics = self.metrics()
    run_files.write(files["table"], nuscenes_metrics.paper_table(
        metrics, f"nuScenes prediction challenge, {tag} at step {step} "
        f"({len(self.accumulator.tokens)} of the split's {len(self.index.tokens)} "
        "instances)" + (f"; {self.answers_label}" if self.answers_label else "")))
    return metrics, files
