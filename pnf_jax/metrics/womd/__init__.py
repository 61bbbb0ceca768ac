"""WOMD motion metrics equal to the official `MotionMetrics` op (shared/notes/METRICS.md part A).

  config.py            the challenge's thresholds, horizons and buckets
  inputs.py            the op's input checks and scenario rules, host side
  geometry.py          overlap boxes, headings, trajectory classes
  groups.py            per-group records: the jittable arithmetic of one batch
  accumulator.py       streaming over a dataset: merge, save, load, result
  average_precision.py mAP and soft mAP as the op computes them
  motion_metrics.py    the entry points below
"""

from pnf_jax.metrics.womd.accumulator import MotionMetricsAccumulator, leaderboard_average
from pnf_jax.metrics.womd.groups import GroupRecords, group_records
from pnf_jax.metrics.womd.inputs import MotionInputs, prepare_inputs, resolve_inputs
from pnf_jax.metrics.womd.motion_metrics import motion_metrics, motion_metrics_accumulator
