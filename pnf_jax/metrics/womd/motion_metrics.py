"""WOMD motion metrics that reproduce the official `MotionMetrics` op (METRICS.md part A).

Entry points:
- `motion_metrics(...)`: the op's inputs and layout, the official breakdown dict back.
- `MotionMetricsAccumulator` (re-exported): whole-dataset streaming evaluation.
- `predictions_to_metric_inputs(batch, trajectories, scores)`: a `Batch` plus model outputs in
  the target frame -> the op's layout (global frame, 2 Hz), jittable.
- `batch_group_records(batch, trajectories, scores)`: the jitted per-batch part for streaming.

The leaderboard entry averages the 3 horizons, then the present object types; the 2023-2024
challenges rank by its SoftmAP (then MissRate).

The op's surprising behaviours are matched on purpose and listed where they are implemented:
only the first 6 modes in input order count; the overlap mode is the arg-max of scores divided
by their sum (so the most negative log-prob wins); a slot whose agent has no valid state is
scored against the first valid track; rows sharing a scenario id are merged; duplicate hits
are false positives in mAP and dropped in soft mAP; FPs sort before TPs on equal scores.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator, leaderboard_average
from pnf_jax.metrics.womd.groups import GroupRecords, group_records
from pnf_jax.metrics.womd.inputs import MotionInputs, prepare_inputs, resolve_inputs

__all__ = ["motion_metrics", "motion_metrics_accumulator", "predictions_to_metric_inputs",
           "batch_group_records", "MotionMetricsAccumulator",
           "leaderboard_average",
           "GroupRecords", "MotionInputs", "group_records", "prepare_inputs", "resolve_inputs"]


def motion_metrics(prediction_trajectory, prediction_score, ground_truth_trajectory,
                   ground_truth_is_valid, prediction_ground_truth_indices,
                   prediction_ground_truth_indices_mask, object_type, object_id=None,
                   scenario_id=None, config: cfg.MotionMetricsConfig | None = None
                   ) -> dict[str, dict[str, float]]:
  """The official op on one set of inputs (numpy or JAX arrays; computed on the host).

  Args:
    prediction_trajectory: [B,M,K,N,16,2] global-frame positions at 0.5 s ... 8 s.
    prediction_score: [B,M,K] confidences (any sign; only order and sum matter).
    ground_truth_trajectory: [B,A,91,7] (x, y, length, width, heading, vx, vy).
    ground_truth_is_valid: [B,A,91] bool.
    prediction_ground_truth_indices: [B,M,N] int, agent column of each predicted slot.
    prediction_ground_truth_indices_mask: [B,M,N] bool.
    object_type: [B,A] int in 0..4.
    object_id: [B,A] int, default the column index.
    scenario_id: [B] str/bytes, default the row number; equal ids are merged.
    config: default the challenge config.

  Returns:
    {breakdown name: {"minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "SoftmAP"}} for
    TYPE_{VEHICLE,PEDESTRIAN,CYCLIST}_{5,9,15}, plus "leaderboard" (see
    `leaderboard_average`). Raises ValueError where the op would abort.
  """
  return motion_metrics_accumulator(
      prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
      prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
      object_id, scenario_id, config).result()


def motion_metrics_accumulator(prediction_trajectory, prediction_score,
                               ground_truth_trajectory, ground_truth_is_valid,
                               prediction_ground_truth_indices,
                               prediction_ground_truth_indices_mask, object_type,
                               object_id=None, scenario_id=None,
                               config: cfg.MotionMetricsConfig | None = None
                               ) -> MotionMetricsAccumulator:
  """Like `motion_metrics`, but returns the accumulator (per-scenario values, merging)."""
  config = config or cfg.challenge_config()
  inputs, ids = prepare_inputs(
      prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
      prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
      object_id, scenario_id, config)
  acc = MotionMetricsAccumulator(config)
  acc.add(group_records(inputs, config, xp=np), ids)
  return acc


# 2 Hz subsampling of the 80 future steps: 0.5 s, 1.0 s, ..., 8.0 s.
FUTURE_INDICES_2HZ = np.arange(4, 80, 5)


def predictions_to_metric_inputs(batch, trajectories, scores, xp=jnp) -> dict:
  """A `Batch` and its target-frame predictions -> `motion_metrics` keyword arguments.

  Args:
    batch: `pnf_jax.data.batch.Batch` (numpy or jax arrays).
    trajectories: [B,T,K,80,2] target-frame positions at 10 Hz (K=6 after aggregation).
    scores: [B,T,K] mode scores.
    xp: jax.numpy (default, jittable) or numpy.

  Returns:
    dict with the op's arguments: M = T targets, N = 1 agent per group, positions rotated
    and shifted into the global frame and subsampled to 2 Hz. Targets that are padding, or
    in rows with scenario_valid False, are masked out. `scenario_id` is not included (it is
    host data: use `batch.scenario_ids()`).
  """
  traj = xp.asarray(trajectories)[..., FUTURE_INDICES_2HZ, :].astype(xp.float32)
  heading = xp.asarray(batch.frame_heading).astype(xp.float32)[:, :, None, None]
  c, s = xp.cos(heading), xp.sin(heading)
  x, y = traj[..., 0], traj[..., 1]
  origin = xp.asarray(batch.frame_origin).astype(xp.float32)[:, :, None, None, :]
  glob = xp.stack([c * x - s * y, s * x + c * y], axis=-1) + origin  # [B,T,K,16,2]
  mask = xp.asarray(batch.target_valid) & xp.asarray(batch.scenario_valid)[:, None]
  slot = xp.where(mask, xp.asarray(batch.target_slot), 0)
  return {
      "prediction_trajectory": glob[:, :, :, None],  # [B,T,K,1,16,2]
      "prediction_score": xp.asarray(scores).astype(xp.float32),
      "ground_truth_trajectory": xp.asarray(batch.gt_trajectory),
      "ground_truth_is_valid": xp.asarray(batch.gt_valid),
      "prediction_ground_truth_indices": slot[..., None].astype(xp.int32),
      "prediction_ground_truth_indices_mask": mask[..., None],
      "object_type": xp.asarray(batch.object_type),
      "object_id": xp.asarray(batch.object_id),
  }


@functools.partial(jax.jit, static_argnames=("config",))
def batch_group_records(batch, trajectories, scores,
                        config: cfg.MotionMetricsConfig = cfg.MotionMetricsConfig()
                        ) -> GroupRecords:
  """The jitted per-batch part: `Batch` + predictions -> per-group records (device side).

  Feed the result to `MotionMetricsAccumulator.add(records, batch.scenario_ids(),
  batch.scenario_valid)`. Rows are not merged by scenario id (the pipeline yields each
  scenario once). float32 unless jax_enable_x64: thresholds hit exactly on the boundary can
  differ from the op in the last bit; `motion_metrics` is the exact float64 path.
  """
  op = predictions_to_metric_inputs(batch, trajectories, scores, xp=jnp)
  inputs = resolve_inputs(jnp, **op)
  return group_records(inputs, config, xp=jnp)
