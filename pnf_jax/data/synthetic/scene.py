"""One synthetic scenario: map, agents, simulation, the SDC's view, targets and hidden labels.

`sample_scenario(seed_sequence, cfg, scenario_id)` returns a `Scenario` whose `features` are the
WOMD tf.Example arrays (keys and shapes of `womd_spec.feature_shapes`) and whose `hidden` is the
JSON record of the hidden variables (see `hidden.py`). `sample_scenarios` makes many, the same
ones, several at a time: their simulations run together (`behaviour.simulate_scenes`).
"""

from __future__ import annotations

import dataclasses
from typing import Generator, Iterable, Iterator

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import agents as agents_lib
from pnf_jax.data.synthetic import behaviour, hidden, maps, roadgraph, sensor

# Scenes simulated together by sample_scenarios: more share each pass's fixed cost, but the
# pair tests grow with the scenes and dominate beyond this (bench/synthetic.py).
SCENES_PER_PASS = 8
CLASS_TO_TYPE = {"vehicle": womd_spec.TYPE_VEHICLE, "pedestrian": womd_spec.TYPE_PEDESTRIAN,
                 "cyclist": womd_spec.TYPE_CYCLIST}


@dataclasses.dataclass
class Scenario:
  """A generated scenario.

  Attributes:
    scenario_id: str, at most 32 utf-8 bytes, prefixed "syn".
    features: WOMD key -> numpy array (shapes of womd_spec.feature_shapes, flattened on write).
    hidden: the hidden-variable record (scenario_id; the present answers `scene` and `agents`
      by slot; the future oracle's `scene_future_oracle` and `agents_future_oracle`; generator
      facts).
    target_plans: the hidden-plan kind of each tracks_to_predict in slot order ("" none; see
      agents.AgentMeta.plan); not written to the records, for measurements.
  """
  scenario_id: str
  features: dict
  hidden: dict
  target_plans: list = dataclasses.field(default_factory=list)


def _weighted(rng, weights) -> str:
  keys = list(weights.keys())
  p = np.array([float(weights[k]) for k in keys])
  return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def _simulate_clean(m, spec, meta):
  """Simulates; agents that overlap another or exceed physical limits are removed. The scene
  is simulated again (twice at most) only when a kept agent reacted to a removed one (braked
  for it, waited for it at a kerb, or yielded to it as an emergency vehicle); otherwise the
  removal changes no one else's motion. The output has neither overlaps nor violations."""
  for attempt in range(3):
    ro = yield spec, m  # simulated by the caller (see sample_scenarios)
    bad = sensor.implausible_agents(ro, spec, meta)
    if not bad.any():
      return spec, meta, ro
    keep = ~bad
    led = np.isin(ro.leader[keep], np.flatnonzero(bad)).any()
    waited = ro.blocked_by[np.ix_(keep, bad)].any()
    reacted = led or waited or (spec.is_ev & bad).any()
    if not reacted or attempt == 2:
      return spec.subset(keep), meta.subset(keep), _subset_rollout(ro, keep)
    spec, meta = spec.subset(keep), meta.subset(keep)
  raise AssertionError("unreachable")


def _subset_rollout(ro, keep):
  fields = {}
  for f in dataclasses.fields(ro):
    x = getattr(ro, f.name)
    fields[f.name] = x if f.name == "light_states" else x[keep]
  fields["blocked_by"] = ro.blocked_by[np.ix_(keep, keep)]
  new_index = np.where(keep, np.cumsum(keep) - 1, -1)
  fields["leader"] = np.where(fields["leader"] >= 0, new_index[np.maximum(fields["leader"], 0)], -1)
  return behaviour.Rollout(**fields)


def sample_scenario(seed: np.random.SeedSequence, cfg, scenario_id: str) -> Scenario:
  """Generates one scenario, deterministic for `seed`."""
  return next(sample_scenarios([(seed, scenario_id)], cfg))


def sample_scenarios(jobs: Iterable[tuple[np.random.SeedSequence, str]], cfg,
                     scenes_per_pass: int = SCENES_PER_PASS) -> Iterator[Scenario]:
  """The scenario of each (seed, scenario id) in `jobs`, in order: each the one
  `sample_scenario` gives (bit for bit), made `scenes_per_pass` at a time.

  Each scenario is a coroutine that draws its own random numbers and stops at every simulation
  it needs; the waiting simulations run as one `behaviour.simulate_scenes` pass, because
  numpy's per-call overhead dominates a scene of a few dozen agents (bench/synthetic.py).
  """
  jobs = iter(jobs)
  waiting: dict[int, tuple[Generator, tuple]] = {}  # job index -> (coroutine, its request)
  finished: dict[int, Scenario] = {}
  started = emitted = 0
  more = True
  while True:
    while more and len(waiting) < scenes_per_pass:
      job = next(jobs, None)
      if job is None:
        more = False
        break
      steps = _scenario_steps(*job, cfg)
      waiting[started] = (steps, next(steps))  # every scenario simulates at least once
      started += 1
    while emitted in finished:
      yield finished.pop(emitted)
      emitted += 1
    if not waiting:
      return
    order = list(waiting)
    rollouts = behaviour.simulate_scenes([waiting[i][1][0] for i in order],
                                         [waiting[i][1][1] for i in order],
                                         womd_spec.NUM_STEPS, cfg.warmup_steps)
    for i, rollout in zip(order, rollouts):
      steps = waiting.pop(i)[0]
      try:
        waiting[i] = (steps, steps.send(rollout))
      except StopIteration as done:
        finished[i] = done.value


def _scenario_steps(seed: np.random.SeedSequence, scenario_id: str,
                    cfg) -> Generator[tuple, behaviour.Rollout, Scenario]:
  """The scenario as a coroutine: yields (AgentSpecs, MapData) to be simulated, is sent the
  Rollout, returns the Scenario."""
  if len(scenario_id.encode("utf-8")) > 32:
    raise ValueError(f"scenario id {scenario_id!r} is longer than 32 bytes")
  rng = np.random.default_rng(seed)
  c = womd_spec.CURRENT_INDEX
  for _ in range(50):  # resample the rare scene without an SDC or a predictable agent
    kind = _weighted(rng, cfg.map_weights)
    m = maps.sample_map(rng, kind, cfg)
    weather = _weighted(rng, cfg.weather_weights)
    time_of_day = _weighted(rng, cfg.time_of_day_weights)
    if weather == "DARK":
      time_of_day = "NIGHT"
    spec, meta = agents_lib.sample_agents(rng, m, cfg, weather, time_of_day)
    spec, meta, ro = yield from _simulate_clean(m, spec, meta)
    sdc = sensor.choose_sdc(rng, ro, spec, meta, m)
    if sdc < 0:
      continue
    visible, occluded_fraction = sensor.observe(rng, ro, spec, meta, sdc, cfg, m.extent)
    # Keep agents seen at least once, nearest the SDC first if there are too many.
    seen = np.flatnonzero(visible.any(1))
    dist = np.linalg.norm(ro.xy[seen, c] - ro.xy[sdc, c], axis=1)
    seen = seen[np.argsort(dist)][:womd_spec.NUM_AGENTS]
    labels = hidden.agent_labels(ro, spec, meta, m, sdc, occluded_fraction,
                                 weather=weather, time_of_day=time_of_day)
    targets = sensor.choose_targets(rng, seen, visible, labels, meta, sdc, cfg.max_targets,
                                   ro.speed)
    if targets:
      break
  else:
    raise RuntimeError(f"{scenario_id}: no scene with an SDC and a target in 50 tries")
  rerolled = None
  if cfg.future_seed >= 0:
    # Everything up to now as drawn above (the scene's own generator keeps its sequence, so
    # every byte of the history is the same); only what acts later is drawn again.
    ro, visible, labels, rerolled = yield from _reroll_future(
        seed, cfg, m, spec, meta, ro, sdc, visible, labels, occluded_fraction, weather,
        time_of_day)
  interest = sensor.objects_of_interest(ro, visible, seen, sdc)
  slots = rng.permutation(len(seen))  # slot of each kept agent
  # The targets keep their random slots as a set, in rank order: readers that take the first
  # few tracks_to_predict by slot (as the pipeline does) get the most interesting ones.
  pos = [int(np.flatnonzero(seen == a)[0]) for a in targets]
  slots[pos] = np.sort(slots[pos])
  agent_at_slot = np.full(womd_spec.NUM_AGENTS, -1)
  agent_at_slot[slots] = seen
  features = _state_features(rng, ro, spec, meta, visible, agent_at_slot, sdc, targets, interest,
                             labels)
  pose = _global_pose(rng)
  _apply_pose(features, pose)
  features.update(roadgraph.roadgraph_features(m, pose, ro.xy[sdc, c], cfg))
  features.update(roadgraph.traffic_light_features(m, ro.light_states, pose))
  features["scenario/id"] = np.array([scenario_id.encode("utf-8")], dtype=object)
  view = hidden.present_view(ro, spec, meta, m, sdc, occluded_fraction, weather=weather,
                             time_of_day=time_of_day)
  present = hidden.present_agent_answers(view)
  answered = [(str(int(slot)), int(a)) for slot, a in enumerate(agent_at_slot)
              if a >= 0 and visible[a, c]]
  record = {
      "scenario_id": scenario_id,
      "scene": hidden.present_scene_answers(view),
      "agents": {slot: present[a] for slot, a in answered},
      "scene_future_oracle": hidden.scene_labels(ro, spec, m, sdc, weather, time_of_day),
      "agents_future_oracle": {slot: labels[a] for slot, a in answered},
      "generator": "pnf_jax.data.synthetic (synthetic, not real WOMD)",
      "map_kind": kind,
  }
  if rerolled is not None:
    record["future_seed"] = int(cfg.future_seed)
    record["future_rerolled"] = bool(rerolled)
  plans = [str(meta.plan[a]) for a in agent_at_slot if a >= 0 and a in targets]
  return Scenario(scenario_id=scenario_id, features=features, hidden=record, target_plans=plans)


_PAST_FIELDS = ("xy", "heading", "speed", "velocity", "brake_light", "s", "leader")
FUTURE_TRIES = 5


def _reroll_future(seed, cfg, m, spec, meta, ro, sdc, visible, labels, occluded_fraction,
                   weather, time_of_day):
  """(rollout, visibility, future-oracle labels, rerolled) with the random choices acting after
  the current step drawn again from the scenario's seed and `cfg.future_seed`
  (`agents.reroll_future`), simulated again. The steps up to the current one must come out
  identical and the new future plausible; after FUTURE_TRIES draws that are not, the scene
  keeps its own future (rerolled False)."""
  c = womd_spec.CURRENT_INDEX
  frng = np.random.default_rng(np.random.SeedSequence(
      seed.entropy, spawn_key=tuple(seed.spawn_key) + (0xF0, int(cfg.future_seed))))
  for _ in range(FUTURE_TRIES):
    spec2 = agents_lib.reroll_future(spec, meta, frng, c * behaviour.DT, cfg)
    ro2 = yield spec2, m
    same_past = all(np.array_equal(getattr(ro2, f)[:, :c + 1], getattr(ro, f)[:, :c + 1])
                    for f in _PAST_FIELDS)
    if same_past and not sensor.implausible_agents(ro2, spec2, meta).any():
      break
  else:
    return ro, visible, labels, False
  # What the sensor sees later follows the new motion; up to now it is the same.
  seen_later, _ = sensor.observe(frng, ro2, spec2, meta, sdc, cfg, m.extent)
  visible = np.concatenate([visible[:, :c + 1], seen_later[:, c + 1:]], axis=1)
  labels = hidden.agent_labels(ro2, spec2, meta, m, sdc, occluded_fraction, weather=weather,
                               time_of_day=time_of_day)
  return ro2, visible, labels, True


def _state_features(rng, ro, spec, meta, visible, agent_at_slot, sdc, targets, interest, labels):
  n, g = womd_spec.NUM_AGENTS, womd_spec.NUM_STEPS
  valid = np.zeros((n, g), bool)
  have = agent_at_slot >= 0
  idx = np.maximum(agent_at_slot, 0)
  valid[have] = visible[agent_at_slot[have]]
  heading = ro.heading[idx]
  speed = ro.speed[idx]
  vel = ro.velocity[idx]
  vel_yaw = np.where(speed > 0.2, np.arctan2(vel[..., 1], vel[..., 0]), heading)
  height = meta.height[idx]
  per_step = {
      "x": ro.xy[idx, :, 0], "y": ro.xy[idx, :, 1], "z": np.repeat(0.5 * height[:, None], g, 1),
      "bbox_yaw": heading, "vel_yaw": vel_yaw, "velocity_x": vel[..., 0], "velocity_y": vel[..., 1],
      "speed": speed, "length": np.repeat(spec.length[idx, None], g, 1),
      "width": np.repeat(spec.width[idx, None], g, 1), "height": np.repeat(height[:, None], g, 1),
  }
  jitter = rng.integers(-60, 60, size=g)
  jitter[0] = 0
  times = (np.arange(g) * 100_000 + jitter).astype(np.int64)
  out = {}
  spans = {"past": slice(0, womd_spec.NUM_PAST), "current": slice(womd_spec.CURRENT_INDEX,
                                                                   womd_spec.CURRENT_INDEX + 1),
           "future": slice(womd_spec.NUM_HISTORY, g)}
  for span, sl in spans.items():
    v = valid[:, sl]
    for key, arr in per_step.items():
      out[f"state/{span}/{key}"] = np.where(v, arr[:, sl], -1.0).astype(np.float32)
    out[f"state/{span}/valid"] = v.astype(np.int64)
    out[f"state/{span}/timestamp_micros"] = np.where(v, times[None, sl], -1).astype(np.int64)
  ids = np.full(n, -1.0, np.float32)
  ids[have] = rng.choice(np.arange(1, 1000), size=int(have.sum()), replace=False)
  types = np.full(n, -1.0, np.float32)
  types[have] = [CLASS_TO_TYPE[meta.agent_class[a]] for a in agent_at_slot[have]]
  as_flag = lambda agents_set: np.where(have, np.isin(agent_at_slot, list(agents_set)), -1).astype(np.int64)
  out["state/id"] = ids
  out["state/type"] = types
  out["state/is_sdc"] = as_flag([sdc])
  out["state/tracks_to_predict"] = as_flag(targets)
  out["state/objects_of_interest"] = as_flag(interest)
  difficulty = np.where(have, 0, -1).astype(np.int64)
  for a in targets:
    slot = int(np.flatnonzero(agent_at_slot == a)[0])
    lab = labels[int(a)]
    hard = any(lab.get(q) == "YES" for q in ("turn", "u_turn", "cross", "heavy_occlusion", "jaywalking"))
    difficulty[slot] = 2 if hard or not valid[slot, womd_spec.NUM_HISTORY:].all() else 1
  out["state/difficulty_level"] = difficulty
  return out


@dataclasses.dataclass(frozen=True)
class Pose:
  """Local map frame -> global frame: rotation, translation, ground plane z = z0 + g . xy."""
  theta: float
  offset: np.ndarray
  z0: float
  slope: np.ndarray

  def xy(self, p: np.ndarray) -> np.ndarray:
    c, s = np.cos(self.theta), np.sin(self.theta)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + self.offset

  def ground(self, p_local: np.ndarray) -> np.ndarray:
    return self.z0 + p_local[..., 0] * self.slope[0] + p_local[..., 1] * self.slope[1]


def _global_pose(rng) -> Pose:
  return Pose(theta=float(rng.uniform(-np.pi, np.pi)), offset=rng.uniform(-3000, 3000, size=2),
              z0=float(rng.uniform(-60.0, 250.0)), slope=rng.normal(0.0, 0.01, size=2))


def _apply_pose(f: dict, pose: Pose) -> None:
  """Moves the agent states of `f` (local frame) to the global frame, in place."""
  for span in ("past", "current", "future"):
    valid = f[f"state/{span}/valid"].astype(bool)
    local = np.stack([f[f"state/{span}/x"], f[f"state/{span}/y"]], -1)
    glob = pose.xy(local)
    z = pose.ground(local) + f[f"state/{span}/z"]
    vel = np.stack([f[f"state/{span}/velocity_x"], f[f"state/{span}/velocity_y"]], -1)
    c, s = np.cos(pose.theta), np.sin(pose.theta)
    vel_g = np.stack([c * vel[..., 0] - s * vel[..., 1], s * vel[..., 0] + c * vel[..., 1]], -1)
    wrap = lambda a: np.arctan2(np.sin(a + pose.theta), np.cos(a + pose.theta))
    updates = {"x": glob[..., 0], "y": glob[..., 1], "z": z, "velocity_x": vel_g[..., 0],
               "velocity_y": vel_g[..., 1], "bbox_yaw": wrap(f[f"state/{span}/bbox_yaw"]),
               "vel_yaw": wrap(f[f"state/{span}/vel_yaw"])}
    for key, arr in updates.items():
      f[f"state/{span}/{key}"] = np.where(valid, arr, -1.0).astype(np.float32)
