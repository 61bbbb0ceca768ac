"""The batch types: what the input pipeline yields and the models, metrics and loop consume.

A batch is scene-centric: B scenarios, each holding up to T agent-centric examples (one per
target to predict). Every per-target array is in that target's own frame: origin at the
target's position at the current step, +x along its heading. A model that runs the T examples
of each scenario independently flattens [B,T] into E = B*T (`flatten_targets`); the types
then hold [E,...] arrays with the same fields. A training row read from packed preprocessed
files (`data.pack_targets`, preprocessed.py) holds the examples of consecutive scenarios
instead of one scenario's, every slot filled: its scenario_id is its first target's
scenario's, and the SC's answers, a scenario's, are carried per target for this reason.

Shapes use: B scenarios, T targets per scenario, A context agents per target (slot 0 is the
target itself), H history steps (current last), F future steps, P roadgraph polylines per
target, L points per polyline, S traffic-light slots, N agent slots of the raw scenario, G
ground-truth steps of a track, D_a / D_s the MLLM multi-hot widths (the vocabulary's, given by
the layout). The sizes are those of a `BatchLayout`; WOMD's fixed sizes come from `womd_spec`.

Categories (agent type, roadgraph type, traffic-light state) are int8 ids with -1 for none, one
byte each: the model makes their one-hots on the device (`pnf_jax.models.encoder.with_one_hot`).
Feature columns are named (`AGENT_FEATURES`, ...) and read through the types' properties, never
by number.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator

import jax
import numpy as np

from pnf_jax.data import womd_spec

AGENT_FEATURES = ("x", "y", "cos_heading", "sin_heading", "velocity_x", "velocity_y", "length",
                  "width")
ROADGRAPH_FEATURES = ("x", "y", "dir_x", "dir_y")
TRAFFIC_LIGHT_FEATURES = ("x", "y")
TRACK_FEATURES = ("x", "y", "length", "width", "heading", "velocity_x", "velocity_y")
SCENARIO_ID_BYTES = 32


def columns(features: jax.Array, names: tuple[str, ...], first: str, last: str) -> jax.Array:
  """features[..., first:last] by column name (inclusive), for arrays whose last axis is
  `names`."""
  start, stop = names.index(first), names.index(last) + 1
  return features[..., start:stop]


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
  # The steps of the records read (WOMD's, or the nuScenes converter's): the eval-only tracks
  # hold all of them (G), the history and future windows are taken around its current step.
  timing: womd_spec.Timing = womd_spec.WOMD_TIMING

  @property
  def agent_feature_dim(self) -> int:
    return len(AGENT_FEATURES)

  @property
  def roadgraph_feature_dim(self) -> int:
    return len(ROADGRAPH_FEATURES)

  @property
  def traffic_light_feature_dim(self) -> int:
    return len(TRAFFIC_LIGHT_FEATURES)


def _check(name: str, array: Any, shape: tuple[int, ...], dtype: Any) -> None:
  """Raises ValueError unless `array` has `shape` (None: any size there) and `dtype`."""
  got = tuple(array.shape)
  if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
    want = tuple("?" if w is None else w for w in shape)
    raise ValueError(f"{name}: expected shape {want}, found {got}")
  if np.dtype(array.dtype) != np.dtype(dtype):
    raise ValueError(f"{name}: expected {np.dtype(dtype)}, found {array.dtype}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class AgentHistory:
  """Each target's context agents over the history window (slot 0 is the target).

  Attributes:
    features: [B,T,A,H,8] float32, AGENT_FEATURES in the target frame; 0 where invalid.
    type: [B,T,A] int8, WOMD state/type (0..4); -1 for padding.
    valid: [B,T,A,H] bool.
    slot: [B,T,A] int32, index into the scenario's N agent slots; -1 for padding.
  """
  features: jax.Array
  type: jax.Array
  valid: jax.Array
  slot: jax.Array

  @property
  def xy(self) -> jax.Array:
    """[..., H, 2] positions."""
    return columns(self.features, AGENT_FEATURES, "x", "y")

  @property
  def heading(self) -> jax.Array:
    """[..., H, 2] (cos, sin) of the heading relative to the target frame."""
    return columns(self.features, AGENT_FEATURES, "cos_heading", "sin_heading")

  @property
  def velocity(self) -> jax.Array:
    """[..., H, 2] velocities."""
    return columns(self.features, AGENT_FEATURES, "velocity_x", "velocity_y")

  @property
  def size(self) -> jax.Array:
    """[..., H, 2] (length, width)."""
    return columns(self.features, AGENT_FEATURES, "length", "width")

  def validate(self) -> None:
    *lead, a, h, c = self.features.shape
    lead = tuple(lead)
    _check("agents.features", self.features, lead + (a, h, len(AGENT_FEATURES)), np.float32)
    _check("agents.type", self.type, lead + (a,), np.int8)
    _check("agents.valid", self.valid, lead + (a, h), np.bool_)
    _check("agents.slot", self.slot, lead + (a,), np.int32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Roadgraph:
  """The P nearest polyline segments (up to L points each) of each target.

  Attributes:
    features: [B,T,P,L,4] float32, ROADGRAPH_FEATURES in the target frame; 0 where invalid.
    type: [B,T,P,L] int8, WOMD roadgraph type (0..20); -1 where there is no point.
    valid: [B,T,P,L] bool.
  """
  features: jax.Array
  type: jax.Array
  valid: jax.Array

  @property
  def xy(self) -> jax.Array:
    """[..., L, 2] point positions."""
    return columns(self.features, ROADGRAPH_FEATURES, "x", "y")

  @property
  def direction(self) -> jax.Array:
    """[..., L, 2] unit directions of the road at each point."""
    return columns(self.features, ROADGRAPH_FEATURES, "dir_x", "dir_y")

  def validate(self) -> None:
    *lead, p, l, _ = self.features.shape
    lead = tuple(lead)
    _check("roadgraph.features", self.features, lead + (p, l, len(ROADGRAPH_FEATURES)),
           np.float32)
    _check("roadgraph.type", self.type, lead + (p, l), np.int8)
    _check("roadgraph.valid", self.valid, lead + (p, l), np.bool_)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrafficLights:
  """Traffic-light states over the history window, per target frame.

  Attributes:
    features: [B,T,H,S,2] float32, TRAFFIC_LIGHT_FEATURES (stop point) in the target frame.
    state: [B,T,H,S] int8, WOMD signal state (0..8); -1 where there is none.
    valid: [B,T,H,S] bool.
  """
  features: jax.Array
  state: jax.Array
  valid: jax.Array

  @property
  def xy(self) -> jax.Array:
    """[..., S, 2] stop-point positions."""
    return columns(self.features, TRAFFIC_LIGHT_FEATURES, "x", "y")

  def validate(self) -> None:
    *lead, h, s, _ = self.features.shape
    lead = tuple(lead)
    _check("traffic_lights.features", self.features,
           lead + (h, s, len(TRAFFIC_LIGHT_FEATURES)), np.float32)
    _check("traffic_lights.state", self.state, lead + (h, s), np.int8)
    _check("traffic_lights.valid", self.valid, lead + (h, s), np.bool_)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Targets:
  """The agents to predict: their frames and their futures in those frames.

  Attributes:
    future_xy: [B,T,F,2] float32, future positions in the target frame.
    future_heading: [B,T,F] float32, future headings relative to the frame heading.
    future_velocity: [B,T,F,2] float32, in the target frame.
    future_valid: [B,T,F] bool.
    valid: [B,T] bool, a real target (not padding).
    slot: [B,T] int32, the target's index in the scenario's agent slots; -1 padding.
    type: [B,T] int32, WOMD state/type (1 vehicle, 2 pedestrian, 3 cyclist; 0 padding).
    frame_origin: [B,T,2] float32, global xy of the target frame's origin.
    frame_heading: [B,T] float32, global heading (rad) of the target frame's +x axis.
  """
  future_xy: jax.Array
  future_heading: jax.Array
  future_velocity: jax.Array
  future_valid: jax.Array
  valid: jax.Array
  slot: jax.Array
  type: jax.Array
  frame_origin: jax.Array
  frame_heading: jax.Array

  def validate(self) -> None:
    *lead, f, _ = self.future_xy.shape
    lead = tuple(lead)
    for name, shape, dtype in (
        ("future_xy", (f, 2), np.float32), ("future_heading", (f,), np.float32),
        ("future_velocity", (f, 2), np.float32), ("future_valid", (f,), np.bool_),
        ("valid", (), np.bool_), ("slot", (), np.int32), ("type", (), np.int32),
        ("frame_origin", (2,), np.float32), ("frame_heading", (), np.float32)):
      _check(f"targets.{name}", getattr(self, name), lead + shape, dtype)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class MllmFeatures:
  """The MLLM's answers as multi-hots (all zeros where an agent or scene was not answered).

  Attributes:
    agent_multihot: [B,T,A,D_a] float32, per context agent (the VSA's answers).
    scene_multihot: [B,T,D_s] float32, per target: the SC's answers about the target's
      scenario, zeros for a padding target. Per target rather than per scenario so that a
      row may hold the examples of several scenarios (`data.pack_targets`).
  """
  agent_multihot: jax.Array
  scene_multihot: jax.Array

  def validate(self) -> None:
    _check("mllm.agent_multihot", self.agent_multihot,
           (None,) * (self.agent_multihot.ndim - 1) + (self.agent_multihot.shape[-1],),
           np.float32)
    _check("mllm.scene_multihot", self.scene_multihot,
           (None,) * (self.scene_multihot.ndim - 1) + (self.scene_multihot.shape[-1],),
           np.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Tracks:
  """Every agent slot of the scenario over all its steps, global frame: what the metrics
  score the predictions against (the overlap rate needs the other agents too). Training
  batches carry them with no slots (N = 0): the train step never reads them.

  Attributes:
    trajectory: [B,N,G,7] float32, TRACK_FEATURES; WOMD's -1 fill where a state is invalid.
    valid: [B,N,G] bool.
    object_id: [B,N] int32, WOMD state/id (-1 padding).
    object_type: [B,N] int32, WOMD state/type (0 for empty slots).
  """
  trajectory: jax.Array
  valid: jax.Array
  object_id: jax.Array
  object_type: jax.Array

  @property
  def xy(self) -> jax.Array:
    return columns(self.trajectory, TRACK_FEATURES, "x", "y")

  def validate(self) -> None:
    b, n, g, _ = self.trajectory.shape
    _check("tracks.trajectory", self.trajectory, (b, n, g, len(TRACK_FEATURES)), np.float32)
    _check("tracks.valid", self.valid, (b, n, g), np.bool_)
    _check("tracks.object_id", self.object_id, (b, n), np.int32)
    _check("tracks.object_type", self.object_type, (b, n), np.int32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Batch:
  """B scenarios of agent-centric examples (numpy arrays on the host, jax arrays on devices).

  Attributes:
    agents: AgentHistory [B,T,...].
    roadgraph: Roadgraph [B,T,...].
    traffic_lights: TrafficLights [B,T,...].
    targets: Targets [B,T,...].
    mllm: MllmFeatures.
    tracks: Tracks [B,N,...] (N = 0 in training batches).
    scenario_id: [B,32] uint8, utf-8 scenario id, zero padded (see `scenario_ids`).
    scenario_valid: [B] bool, False for the padding rows of a final eval batch.
  The padding rows of a final eval batch are zeros in every field, the ids included: every
  valid mask there is False.
  """
  agents: AgentHistory
  roadgraph: Roadgraph
  traffic_lights: TrafficLights
  targets: Targets
  mllm: MllmFeatures
  tracks: Tracks
  scenario_id: jax.Array
  scenario_valid: jax.Array

  @property
  def batch_size(self) -> int:
    return self.scenario_valid.shape[0]

  def scenario_ids(self) -> list[str]:
    """Decodes `scenario_id` to strings (host side)."""
    raw = np.asarray(self.scenario_id)
    return [bytes(row).rstrip(b"\0").decode("utf-8") for row in raw]

  def validate(self, layout: BatchLayout | None = None, training: bool = False) -> None:
    """Raises ValueError on a field of the wrong shape or dtype: each part's own consistency,
    and with `layout` every field against `batch_spec(layout, B, training)`."""
    for part in (self.agents, self.roadgraph, self.traffic_lights, self.targets, self.mllm,
                 self.tracks):
      part.validate()
    b, t = self.targets.valid.shape
    for name, value, lead in (
        ("agents.features", self.agents.features, (b, t)),
        ("roadgraph.features", self.roadgraph.features, (b, t)),
        ("traffic_lights.features", self.traffic_lights.features, (b, t)),
        ("mllm.agent_multihot", self.mllm.agent_multihot, (b, t)),
        ("mllm.scene_multihot", self.mllm.scene_multihot, (b, t)),
        ("tracks.trajectory", self.tracks.trajectory, (b,)),
        ("scenario_id", self.scenario_id, (b,)), ("scenario_valid", self.scenario_valid, (b,))):
      if tuple(value.shape[:len(lead)]) != lead:
        raise ValueError(f"{name}: leading dims {tuple(value.shape[:len(lead)])}, the "
                         f"targets' are {lead}")
    if layout is None:
      return
    want = flatten(batch_spec(layout, self.batch_size, training))
    for name, got in flatten(self).items():
      if tuple(got.shape) != want[name].shape or np.dtype(got.dtype) != want[name].dtype:
        raise ValueError(f"Batch.{name.replace('/', '.')}: expected {want[name].shape} "
                         f"{want[name].dtype}, found {tuple(got.shape)} {got.dtype}")


# -- flat names: the input pipeline and the preprocessed files carry a batch as a flat dict
# of "part/field" keys (tf.data maps, pads and stores those); `unflatten` builds the types.

def _named_leaves(tree: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
  for field in dataclasses.fields(tree):
    value = getattr(tree, field.name)
    if dataclasses.is_dataclass(value):
      yield from _named_leaves(value, f"{prefix}{field.name}/")
    else:
      yield f"{prefix}{field.name}", value


def flatten(batch: Batch) -> dict[str, Any]:
  """{"agents/features": ..., ..., "scenario_valid": ...} in field order."""
  return dict(_named_leaves(batch))


def unflatten(fields: dict[str, Any]) -> Batch:
  """The Batch of a `flatten` dict (every key, no other)."""
  missing = [name for name in FIELD_NAMES if name not in fields]
  if missing:
    raise ValueError(f"batch fields missing: {missing}")
  parts = {}
  for field in dataclasses.fields(Batch):
    cls = _PARTS.get(field.name)
    if cls is None:
      parts[field.name] = fields[field.name]
    else:
      parts[field.name] = cls(**{f.name: fields[f"{field.name}/{f.name}"]
                                 for f in dataclasses.fields(cls)})
  if len(fields) != len(FIELD_NAMES):
    raise ValueError(f"unexpected batch fields {sorted(set(fields) - set(FIELD_NAMES))}")
  return Batch(**parts)


def replace_fields(batch: Batch, changes: dict[str, Any]) -> Batch:
  """A copy of `batch` with the flat fields in `changes` ("part/field" names) replaced."""
  fields = flatten(batch)
  unknown = set(changes) - set(fields)
  if unknown:
    raise KeyError(f"no batch fields {sorted(unknown)}; fields: {list(fields)}")
  return unflatten({**fields, **changes})


_PARTS = {"agents": AgentHistory, "roadgraph": Roadgraph, "traffic_lights": TrafficLights,
          "targets": Targets, "mllm": MllmFeatures, "tracks": Tracks}
FIELD_NAMES = tuple(
    f"{part}/{f.name}" if part in _PARTS else part
    for part in (f.name for f in dataclasses.fields(Batch))
    for f in (dataclasses.fields(_PARTS[part]) if part in _PARTS else [None]))
# The transform's counters, carried beside a batch's fields and summed by
# `records.PipelineStats`: (name, per-scenario shape, dtype).
COUNTERS = (("nonfinite_states", (), np.dtype(np.int32)),)
# The fields of a row as a whole; every other part is per target ([B,T,...]) but the tracks.
ROW_FIELDS = ("scenario_id", "scenario_valid")
# What only evaluation reads: every agent's track (the overlap metric needs them all), half of
# a scenario's bytes at small layouts. Training batches carry it with N = 0 slots.
EVAL_ONLY_PART = "tracks"


def flatten_targets(part: Any) -> Any:
  """A [B,T,...] part -> the same type of [E,...] arrays, E = B*T examples."""
  return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), part)


def batch_spec(layout: BatchLayout, batch_size: int, training: bool = False) -> Batch:
  """The shape and dtype of every field (a Batch of jax.ShapeDtypeStruct): the single source
  of the layout.

  training: the tracks have N = 0 agent slots (the train step never reads them, so the input
  pipeline neither copies nor transfers them).
  """
  b, t, a, h, f = (batch_size, layout.num_targets, layout.num_agents, layout.num_history,
                   layout.num_future)
  p, l, s = layout.num_polylines, layout.points_per_polyline, layout.num_traffic_lights
  n = 0 if training else womd_spec.NUM_AGENTS
  g = layout.timing.num_steps
  f32, i32, i8, bool_ = np.float32, np.int32, np.int8, np.bool_

  def spec(shape, dtype):
    return jax.ShapeDtypeStruct(shape, np.dtype(dtype))

  return Batch(
      agents=AgentHistory(features=spec((b, t, a, h, layout.agent_feature_dim), f32),
                          type=spec((b, t, a), i8), valid=spec((b, t, a, h), bool_),
                          slot=spec((b, t, a), i32)),
      roadgraph=Roadgraph(features=spec((b, t, p, l, layout.roadgraph_feature_dim), f32),
                          type=spec((b, t, p, l), i8), valid=spec((b, t, p, l), bool_)),
      traffic_lights=TrafficLights(
          features=spec((b, t, h, s, layout.traffic_light_feature_dim), f32),
          state=spec((b, t, h, s), i8), valid=spec((b, t, h, s), bool_)),
      targets=Targets(future_xy=spec((b, t, f, 2), f32), future_heading=spec((b, t, f), f32),
                      future_velocity=spec((b, t, f, 2), f32),
                      future_valid=spec((b, t, f), bool_), valid=spec((b, t), bool_),
                      slot=spec((b, t), i32), type=spec((b, t), i32),
                      frame_origin=spec((b, t, 2), f32), frame_heading=spec((b, t), f32)),
      mllm=MllmFeatures(agent_multihot=spec((b, t, a, layout.agent_multihot_dim), f32),
                        scene_multihot=spec((b, t, layout.scene_multihot_dim), f32)),
      tracks=Tracks(trajectory=spec((b, n, g, len(TRACK_FEATURES)), f32),
                    valid=spec((b, n, g), bool_), object_id=spec((b, n), i32),
                    object_type=spec((b, n), i32)),
      scenario_id=spec((b, SCENARIO_ID_BYTES), np.uint8),
      scenario_valid=spec((b,), bool_))


def zeros_batch(layout: BatchLayout, batch_size: int) -> Batch:
  """An all-padding batch (every mask False) with the layout's shapes, e.g. for init."""
  return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), batch_spec(layout, batch_size))


def random_batch(layout: BatchLayout, batch_size: int, seed: int = 0,
                 valid_fraction: float = 0.9) -> Batch:
  """A batch of random values with random masks, for shape tests and benchmarks."""
  rng = np.random.default_rng(seed)

  def draw(s):
    if s.dtype == np.bool_:
      return rng.random(s.shape) < valid_fraction
    if s.dtype == np.float32:
      return rng.normal(size=s.shape).astype(np.float32)
    return rng.integers(0, 4, size=s.shape).astype(s.dtype)

  batch = jax.tree.map(draw, batch_spec(layout, batch_size))  # leaves in field order
  batch.targets.valid[:, 0] = True  # at least one target per scenario
  batch.agents.valid[..., 0, -1] = True  # every target is valid at the current step
  batch.targets.future_xy = np.cumsum(batch.targets.future_xy, axis=-2).astype(np.float32)
  return batch
