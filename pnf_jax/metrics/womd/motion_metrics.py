"""WOMD motion metrics that reproduce the official `MotionMetrics` op (METRICS.md part A).

Entry points:
- `motion_metrics(...)`: the op's inputs and layout, the official breakdown dict back.
- `motion_metrics_accumulator(...)`: the same, as a mergeable accumulator.
The package also exports `MotionMetricsAccumulator` (whole-dataset streaming evaluation) and
`group_records` (the jittable per-batch part, on the op's inputs; a training run's batches
reach it through `pnf_jax.train.scoring`).

The leaderboard entry averages the 3 horizons, then the present object types; the 2023-2024
challenges rank by its SoftmAP (then MissRate).

The op's surprising behaviours are matched on purpose and listed where they are implemented:
only the first 6 modes in input order count; the overlap mode is the arg-max of scores divided
by their sum (so the most negative log-prob wins); a slot whose agent has no valid state is
scored against the first valid track; rows sharing a scenario id are merged; duplicate hits
are false positives in mAP and dropped in soft mAP; FPs sort before TPs on equal scores.
"""

from __future__ import annotations

import numpy as np

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator
from pnf_jax.metrics.womd.groups import group_records
from pnf_jax.metrics.womd.inputs import prepare_inputs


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
