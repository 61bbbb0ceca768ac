"""A batch and its predictions -> the WOMD metric records: where the batch types meet the
official op's layout.

The model predicts in each target's frame at 10 Hz; the op scores global-frame positions at
2 Hz against every agent's track. `metric_inputs` converts (one frame transform,
`pnf_jax.data.frames`), and `group_records` is the jitted per-batch part of a streaming
evaluation, fed to `MotionMetricsAccumulator.add(records, batch.scenario_ids(),
batch.scenario_valid)`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from pnf_jax.data import frames
from pnf_jax.data.batch import Batch
from pnf_jax.metrics import womd
from pnf_jax.metrics.womd import config as womd_config


def metric_inputs(batch: Batch, trajectories, scores, xp=jnp) -> dict:
  """A `Batch` and its target-frame predictions -> `womd.motion_metrics` keyword arguments.

  Args:
    batch: the Batch (numpy or jax arrays) with its tracks.
    trajectories: [B,T,K,80,2] target-frame positions at 10 Hz (K=6 after aggregation).
    scores: [B,T,K] mode scores.
    xp: jax.numpy (default, jittable) or numpy.

  Returns:
    dict with the op's arguments: M = T targets, N = 1 agent per group, positions in the
    global frame at 2 Hz. Targets that are padding, or in rows with scenario_valid False, are
    masked out. `scenario_id` is not included (it is host data: use `batch.scenario_ids()`).
  """
  targets, tracks = batch.targets, batch.tracks
  traj = xp.asarray(trajectories)[..., womd_config.FUTURE_INDICES_2HZ, :].astype(xp.float32)
  glob = frames.to_global(traj, targets.frame_origin, targets.frame_heading, xp)  # [B,T,K,16,2]
  mask = xp.asarray(targets.valid) & xp.asarray(batch.scenario_valid)[:, None]
  slot = xp.where(mask, xp.asarray(targets.slot), 0)
  return {
      "prediction_trajectory": glob[:, :, :, None],  # [B,T,K,1,16,2]
      "prediction_score": xp.asarray(scores).astype(xp.float32),
      "ground_truth_trajectory": xp.asarray(tracks.trajectory),
      "ground_truth_is_valid": xp.asarray(tracks.valid),
      "prediction_ground_truth_indices": slot[..., None].astype(xp.int32),
      "prediction_ground_truth_indices_mask": mask[..., None],
      "object_type": xp.asarray(tracks.object_type),
      "object_id": xp.asarray(tracks.object_id),
  }


@functools.partial(jax.jit, static_argnames=("config",))
def group_records(batch: Batch, trajectories, scores,
                  config: womd_config.MotionMetricsConfig = womd_config.MotionMetricsConfig()
                  ) -> womd.GroupRecords:
  """The jitted per-batch part: `Batch` + predictions -> per-group records (device side).

  Rows are not merged by scenario id (the pipeline yields each scenario once). float32 unless
  jax_enable_x64: thresholds hit exactly on the boundary can differ from the op in the last
  bit; `womd.motion_metrics` is the exact float64 path.
  """
  inputs = womd.resolve_inputs(jnp, **metric_inputs(batch, trajectories, scores, xp=jnp))
  return womd.group_records(inputs, config, xp=jnp)
