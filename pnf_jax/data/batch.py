"""The one definition of the batch layout that the models, metrics and training loop consume.

A batch is scene-centric: B scenarios, each holding up to T agent-centric examples (one per
`tracks_to_predict` target). Every per-target array is expressed in that target's own frame:
origin at the target's position at the current step, +x along its heading.

Shapes use: B scenarios, T targets per scenario, A context agents per target (slot 0 is the
target itself), H history steps (11: 10 past + current, current last), F future steps (80),
P roadgraph polylines per target, L points per polyline, S traffic-light slots (16),
N agent slots of the raw scenario (128), G ground-truth steps (91), D_a / D_s the MLLM
multi-hot widths from `pnf_jax.mllm.vocab`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from pnf_jax.data import womd_spec

# Feature columns, in order. Widths below derive from these lists.
# Categories (agent type, roadgraph type, traffic-light state) are not feature columns but
# fields of their own, int8 ids with -1 for none: one byte each, where their one-hots took 5,
# 21 and 9 floats (the model makes those on the device: `pnf_jax.models.encoder.with_one_hot`).
AGENT_FEATURES = ("x", "y", "cos_heading", "sin_heading", "velocity_x", "velocity_y", "length",
                  "width")
ROADGRAPH_FEATURES = ("x", "y", "dir_x", "dir_y")
TRAFFIC_LIGHT_FEATURES = ("x", "y")
GT_TRAJECTORY_FEATURES = ("x", "y", "length", "width", "heading", "velocity_x", "velocity_y")
SCENARIO_ID_BYTES = 32


@dataclasses.dataclass(frozen=True)
class BatchLayout:
  """Sizes of a batch; every model input width derives from these, the feature lists and the
  category counts (womd_spec.NUM_AGENT_TYPES, ...)."""
  num_targets: int = 8  # T
  num_agents: int = 32  # A, the target included
  num_history: int = womd_spec.NUM_HISTORY  # H
  num_future: int = womd_spec.NUM_FUTURE  # F
  num_polylines: int = 256  # P
  points_per_polyline: int = 20  # L
  num_traffic_lights: int = womd_spec.NUM_TRAFFIC_LIGHTS  # S
  agent_multihot_dim: int = 0  # D_a (0 when the run uses no MLLM features)
  scene_multihot_dim: int = 0  # D_s

  @property
  def agent_feature_dim(self) -> int:
    return len(AGENT_FEATURES)

  @property
  def roadgraph_feature_dim(self) -> int:
    return len(ROADGRAPH_FEATURES)

  @property
  def traffic_light_feature_dim(self) -> int:
    return len(TRAFFIC_LIGHT_FEATURES)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Batch:
  """B scenarios of agent-centric examples. All fields are arrays (numpy or jax).

  Attributes:
    agent_features: [B,T,A,H,8] float32, AGENT_FEATURES in the target frame; slot 0 = target.
    agent_type: [B,T,A] int8, WOMD state/type (0..4) of each context agent; -1 for padding.
    agent_valid: [B,T,A,H] bool.
    agent_slot: [B,T,A] int32, index into the scenario's 128 agent slots; -1 for padding.
    roadgraph_features: [B,T,P,L,4] float32, ROADGRAPH_FEATURES in the target frame.
    roadgraph_type: [B,T,P,L] int8, WOMD roadgraph type (0..20); -1 where there is no point.
    roadgraph_valid: [B,T,P,L] bool.
    traffic_light_features: [B,T,H,S,2] float32, TRAFFIC_LIGHT_FEATURES in the target frame.
    traffic_light_state: [B,T,H,S] int8, WOMD signal state (0..8); -1 where there is none.
    traffic_light_valid: [B,T,H,S] bool.
    target_future_xy: [B,T,F,2] float32, future positions in the target frame.
    target_future_heading: [B,T,F] float32, future headings relative to the frame heading.
    target_future_velocity: [B,T,F,2] float32, in the target frame.
    target_future_valid: [B,T,F] bool.
    target_valid: [B,T] bool, a real target (not padding).
    target_slot: [B,T] int32, the target's index in the scenario's agent slots; -1 padding.
    target_type: [B,T] int32, WOMD state/type (1 vehicle, 2 pedestrian, 3 cyclist).
    frame_origin: [B,T,2] float32, global xy of the target frame's origin.
    frame_heading: [B,T] float32, global heading (rad) of the target frame's +x axis.
    agent_multihot: [B,T,A,D_a] float32, MLLM answers per context agent (zeros: unanswered).
    scene_multihot: [B,D_s] float32, MLLM scene answers (zeros: unanswered).
    gt_trajectory: [B,N,G,7] float32, GT_TRAJECTORY_FEATURES of all agents, global frame.
    gt_valid: [B,N,G] bool.
      (These two are for the eval's metrics; training batches carry them empty, N = 0:
      `batch_spec(..., training=True)`.)
    The padding rows of a final eval batch (scenario_valid False) are zeros in every field,
    the ids included: every valid mask there is False.
    object_id: [B,N] int32, WOMD state/id (-1 padding).
    object_type: [B,N] int32, WOMD state/type (0 for empty slots).
    scenario_id: [B,32] uint8, utf-8 scenario id, zero padded (see `scenario_ids`).
    scenario_valid: [B] bool, False for the padding rows of a final eval batch.
  """
  agent_features: Any
  agent_type: Any
  agent_valid: Any
  agent_slot: Any
  roadgraph_features: Any
  roadgraph_type: Any
  roadgraph_valid: Any
  traffic_light_features: Any
  traffic_light_state: Any
  traffic_light_valid: Any
  target_future_xy: Any
  target_future_heading: Any
  target_future_velocity: Any
  target_future_valid: Any
  target_valid: Any
  target_slot: Any
  target_type: Any
  frame_origin: Any
  frame_heading: Any
  agent_multihot: Any
  scene_multihot: Any
  gt_trajectory: Any
  gt_valid: Any
  object_id: Any
  object_type: Any
  scenario_id: Any
  scenario_valid: Any

  @property
  def batch_size(self) -> int:
    return self.target_valid.shape[0]

  def scenario_ids(self) -> list[str]:
    """Decodes `scenario_id` to strings (host side)."""
    raw = np.asarray(self.scenario_id)
    return [bytes(row).rstrip(b"\0").decode("utf-8") for row in raw]

  def validate(self, layout: BatchLayout, training: bool = False) -> None:
    """Raises ValueError if any field's shape or dtype differs from
    `batch_spec(layout, B, training)`."""
    for name, want in batch_spec(layout, self.batch_size, training).items():
      got = getattr(self, name)
      if tuple(got.shape) != want.shape or np.dtype(got.dtype) != want.dtype:
        raise ValueError(f"Batch.{name}: expected {want.shape} {want.dtype}, "
                         f"found {tuple(got.shape)} {got.dtype}")


# The fields only the eval reads (every agent's 91-step track, for the overlap metric): half
# of a scenario's bytes at the demo's sizes. Training batches carry them with no agents.
EVAL_ONLY_FIELDS = ("gt_trajectory", "gt_valid")


def batch_spec(layout: BatchLayout, batch_size: int,
               training: bool = False) -> dict[str, jax.ShapeDtypeStruct]:
  """Shape and dtype of every Batch field, the single source for the layout.

  training: the EVAL_ONLY_FIELDS have N = 0 agents (the train step never reads them, so the
  input pipeline neither copies nor transfers them).
  """
  b, t, a, h, f = (batch_size, layout.num_targets, layout.num_agents, layout.num_history,
                   layout.num_future)
  p, l, s = layout.num_polylines, layout.points_per_polyline, layout.num_traffic_lights
  n, g = womd_spec.NUM_AGENTS, womd_spec.NUM_STEPS
  n_eval = 0 if training else n
  f32, i32, i8, bool_ = np.dtype("float32"), np.dtype("int32"), np.dtype("int8"), np.dtype("bool")
  shapes = {
      "agent_features": ((b, t, a, h, layout.agent_feature_dim), f32),
      "agent_type": ((b, t, a), i8),
      "agent_valid": ((b, t, a, h), bool_),
      "agent_slot": ((b, t, a), i32),
      "roadgraph_features": ((b, t, p, l, layout.roadgraph_feature_dim), f32),
      "roadgraph_type": ((b, t, p, l), i8),
      "roadgraph_valid": ((b, t, p, l), bool_),
      "traffic_light_features": ((b, t, h, s, layout.traffic_light_feature_dim), f32),
      "traffic_light_state": ((b, t, h, s), i8),
      "traffic_light_valid": ((b, t, h, s), bool_),
      "target_future_xy": ((b, t, f, 2), f32),
      "target_future_heading": ((b, t, f), f32),
      "target_future_velocity": ((b, t, f, 2), f32),
      "target_future_valid": ((b, t, f), bool_),
      "target_valid": ((b, t), bool_),
      "target_slot": ((b, t), i32),
      "target_type": ((b, t), i32),
      "frame_origin": ((b, t, 2), f32),
      "frame_heading": ((b, t), f32),
      "agent_multihot": ((b, t, a, layout.agent_multihot_dim), f32),
      "scene_multihot": ((b, layout.scene_multihot_dim), f32),
      "gt_trajectory": ((b, n_eval, g, len(GT_TRAJECTORY_FEATURES)), f32),
      "gt_valid": ((b, n_eval, g), bool_),
      "object_id": ((b, n), i32),
      "object_type": ((b, n), i32),
      "scenario_id": ((b, SCENARIO_ID_BYTES), np.dtype("uint8")),
      "scenario_valid": ((b,), bool_),
  }
  return {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in shapes.items()}


def zeros_batch(layout: BatchLayout, batch_size: int) -> Batch:
  """An all-padding batch (every mask False) with the layout's shapes, e.g. for init."""
  return Batch(**{k: np.zeros(v.shape, v.dtype) for k, v in batch_spec(layout, batch_size).items()})


def random_batch(layout: BatchLayout, batch_size: int, seed: int = 0,
                 valid_fraction: float = 0.9) -> Batch:
  """A batch of random values with random masks, for shape tests and benchmarks."""
  rng = np.random.default_rng(seed)
  fields = {}
  for k, v in batch_spec(layout, batch_size).items():
    if v.dtype == np.bool_:
      fields[k] = rng.random(v.shape) < valid_fraction
    elif v.dtype == np.float32:
      fields[k] = rng.normal(size=v.shape).astype(np.float32)
    else:
      fields[k] = rng.integers(0, 4, size=v.shape).astype(v.dtype)
  fields["target_valid"][:, 0] = True  # at least one target per scenario
  fields["agent_valid"][..., 0, -1] = True  # every target is valid at the current step
  fields["target_future_xy"] = np.cumsum(fields["target_future_xy"], axis=-2).astype(np.float32)
  return Batch(**fields)
