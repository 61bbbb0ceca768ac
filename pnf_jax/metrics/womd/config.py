"""The WOMD motion-metrics challenge configuration and the names of its breakdowns.

Mirrors `GetChallengeConfig()` of the official `MotionMetrics` op (shared/notes/METRICS.md A1).
Thresholds are float32 in the official config proto, so they are kept as float32 values here
and widened to float64 where the op compares in double.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Object types (WOMD state/type) and the op's priority when a joint group mixes types:
# CYCLIST > PEDESTRIAN > VEHICLE > OTHER > UNSET.
TYPE_UNSET, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = 0, 1, 2, 3, 4
REPORTED_TYPES = (("VEHICLE", TYPE_VEHICLE), ("PEDESTRIAN", TYPE_PEDESTRIAN),
                  ("CYCLIST", TYPE_CYCLIST))
OBJECT_TYPE_PRIORITY = np.array([0, 2, 3, 4, 1], np.int32)  # indexed by object type

# Trajectory types (mAP buckets), numbered as in the official proto.
STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT = 0, 1, 2, 3
LEFT_U_TURN, LEFT_TURN, RIGHT_U_TURN, RIGHT_TURN = 4, 5, 6, 7
NUM_TRAJECTORY_TYPES = 8
# Priority of a joint group's type, indexed by trajectory type (the highest wins).
TRAJECTORY_TYPE_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4], np.int32)

METRIC_NAMES = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "SoftmAP")

# The op's predictions are 2 Hz (0.5 s, 1.0 s, ..., 8.0 s): these indices of the 80 future
# steps at 10 Hz.
FUTURE_INDICES_2HZ = np.arange(4, 80, 5)


@dataclasses.dataclass(frozen=True)
class StepConfig:
  """One evaluation horizon: a 2 Hz prediction step and its miss thresholds (m)."""
  measurement_step: int
  lateral_miss_threshold: float
  longitudinal_miss_threshold: float


@dataclasses.dataclass(frozen=True)
class MotionMetricsConfig:
  """The official `MotionMetricsConfig` fields the metrics use."""
  track_steps_per_second: int = 10
  prediction_steps_per_second: int = 2
  track_history_samples: int = 10
  track_future_samples: int = 80
  speed_lower_bound: float = 1.4
  speed_upper_bound: float = 11.0
  speed_scale_lower: float = 0.5
  speed_scale_upper: float = 1.0
  step_configurations: tuple[StepConfig, ...] = (
      StepConfig(5, 1.0, 2.0), StepConfig(9, 1.8, 3.6), StepConfig(15, 3.0, 6.0))
  max_predictions: int = 6

  @property
  def num_prediction_steps(self) -> int:
    return (self.track_future_samples * self.prediction_steps_per_second
            // self.track_steps_per_second)

  @property
  def num_track_steps(self) -> int:
    return self.track_history_samples + 1 + self.track_future_samples

  @property
  def current_track_step(self) -> int:
    return self.track_history_samples

  def prediction_to_track_steps(self) -> np.ndarray:
    """GT index of every prediction step: 15 + 5 i for the challenge."""
    ratio = self.track_steps_per_second // self.prediction_steps_per_second
    i = np.arange(self.num_prediction_steps)
    return (i + 1) * ratio + self.current_track_step

  def f32(self, name: str) -> float:
    """A float field as the float32 value the op's proto holds, widened to a Python float."""
    return float(np.float32(getattr(self, name)))


def challenge_config() -> MotionMetricsConfig:
  """The 2021-2024 motion-prediction challenge configuration."""
  return MotionMetricsConfig()


def breakdown_names(config: MotionMetricsConfig | None = None) -> list[str]:
  """The op's output order: TYPE_VEHICLE_5, TYPE_VEHICLE_9, ..., TYPE_CYCLIST_15."""
  config = config or challenge_config()
  return [f"TYPE_{name}_{s.measurement_step}" for name, _ in REPORTED_TYPES
          for s in config.step_configurations]
