"""The hidden variables shape the future: emergency vehicles, planned slow-downs, rain."""

import dataclasses

import numpy as np

from pnf_jax.data.synthetic import agents, behaviour, config, maps

CFG = config.get_synthetic_config()


def _scene(kind, seed, weather="SUNNY"):
  rng = np.random.default_rng(seed)
  m = maps.sample_map(rng, kind, CFG)
  spec, meta = agents.sample_agents(rng, m, CFG, weather, "DAY")
  return m, spec, meta


def _copy(spec, **changes):
  fields = {f.name: np.array(getattr(spec, f.name), copy=True) for f in dataclasses.fields(spec)}
  fields.update(changes)
  return behaviour.AgentSpecs(**fields)


def test_vehicles_ahead_of_an_emergency_vehicle_slow_down_and_pull_right():
  for seed in range(20):
    m, spec, meta = _scene("highway", seed)
    moving = np.flatnonzero((meta.agent_class == "vehicle") & (spec.v > 8.0))
    if len(moving) > 3:
      break
  base = behaviour.simulate(_copy(spec, is_ev=np.zeros(spec.num_agents, bool)), m, 91, 10)
  # The emergency vehicle: the moving vehicle with the most vehicles just ahead of it.
  heading = np.stack([np.cos(base.heading[:, 0]), np.sin(base.heading[:, 0])], -1)
  rel = base.xy[:, 0][None] - base.xy[:, 0][:, None]
  ahead = np.einsum("ijk,ik->ij", rel, heading)
  same_way = heading @ heading.T > 0.9
  counts = [((ahead[e] > 5) & (ahead[e] < 60) & same_way[e]).sum() for e in moving]
  e = int(moving[int(np.argmax(counts))])
  others = np.flatnonzero((ahead[e] > 5) & (ahead[e] < 60) & same_way[e])
  assert len(others) >= 1
  is_ev = np.zeros(spec.num_agents, bool)
  is_ev[e] = True
  with_ev = behaviour.simulate(_copy(spec, is_ev=is_ev), m, 91, 10)
  assert with_ev.yielding[others].any()
  drop = base.speed[others, 40:].mean() - with_ev.speed[others, 40:].mean()
  assert drop > 1.0, drop
  # Yielding vehicles move off their path's centre line (to the right).
  offset = np.linalg.norm(with_ev.xy[others] - base.xy[others], axis=-1)
  assert offset.max() > 0.4


def test_brake_lights_come_on_before_the_deceleration_shows():
  """Planned slow-downs: commanded after the current step (1 s), the brake lights at or just
  before the command, the deceleration after it."""
  found = 0
  for seed in range(40):
    m, spec, meta = _scene(("residential", "highway")[seed % 2], seed)
    planned = np.isfinite(spec.slow_t)
    assert (spec.slow_t[planned] >= 1.0).all() and (spec.brake_t[planned] <= spec.slow_t[planned]).all()
    ro = behaviour.simulate(spec, m, 91, 10)
    t_idx = np.arange(91) * behaviour.DT
    for i in np.flatnonzero(planned & (spec.v > 4.0)):
      k = int(np.searchsorted(t_idx, spec.slow_t[i]))
      kb = int(np.searchsorted(t_idx, spec.brake_t[i]))
      if k < 2 or k > 60 or (ro.leader[i, k - 2:k + 10] >= 0).any() or ro.yielding[i, k - 5:k + 10].any():
        continue
      if ro.speed[i, k] < spec.slow_v[i] + 2.0:  # already slower than the plan's target speed
        continue
      accel = np.diff(ro.speed[i]) / behaviour.DT
      assert ro.brake_light[i, kb + 1:k + 2].all()
      assert accel[k - 1] > -1.0  # the light is on, the car has barely slowed
      assert accel[k + 8:k + 12].min() < accel[k - 1] - 0.5  # the deceleration follows
      found += 1
  assert found >= 3


def test_rain_lowers_speeds_and_lengthens_gaps():
  """The same highway scene (same random draws) simulated dry and in rain."""
  drops = []
  for seed in range(3):
    runs = {}
    for w in ("SUNNY", "RAINY"):
      m, spec, meta = _scene("highway", seed, weather=w)
      runs[w] = (spec, behaviour.simulate(spec, m, 91, 10))
    (dry_spec, dry), (wet_spec, wet) = runs["SUNNY"], runs["RAINY"]
    assert dry_spec.num_agents == wet_spec.num_agents
    np.testing.assert_allclose(wet_spec.headway - dry_spec.headway, CFG.weather_extra_headway_s["RAINY"])
    drops.append(1.0 - wet.speed.mean() / dry.speed.mean())
  assert min(drops) > 0.1, drops


def test_scenes_simulated_together_equal_each_alone():
  """simulate_scenes: scenes in one pass move exactly (bit for bit) as each does alone. The
  maps all lie around the origin, so any interaction across scenes would show."""
  scenes = [_scene(kind, seed) for kind, seed in (("four_way_stop", 1), ("four_way_signal", 2),
                                                  ("residential", 3), ("highway", 4),
                                                  ("t_junction", 5))]
  specs = [spec for _, spec, _ in scenes]
  # A highway EV in one scene, to test yielding next to scenes without one.
  specs[3] = _copy(specs[3], is_ev=np.arange(specs[3].num_agents) == 0)
  # What the pass must keep per scene: stop-sign queues, lights, kerb checks, an EV.
  assert specs[0].stop_sign.any() and (specs[1].light >= 0).any() and specs[3].is_ev.any()
  assert any(np.isfinite(sp.gate[:, 0, 0]).any() for sp in specs)
  maps_ = [m for m, _, _ in scenes]
  together = behaviour.simulate_scenes(specs, maps_, 91, 10)
  for spec, m, got in zip(specs, maps_, together):
    alone = behaviour.simulate(spec, m, 91, 10)
    for f in dataclasses.fields(alone):
      np.testing.assert_array_equal(getattr(got, f.name), getattr(alone, f.name), err_msg=f.name)
  assert sum(int((ro.leader >= 0).any()) for ro in together) >= 3  # interactions did happen
