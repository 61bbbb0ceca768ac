"""Knobs of the synthetic WOMD-format scene generator (`config.demo.synthetic`)."""

from __future__ import annotations

import ml_collections

from pnf_jax.data import womd_spec

GENERATOR_VERSION = "pnf_jax-synthetic-6"  # bump when the output for a seed changes


def get_synthetic_config() -> ml_collections.ConfigDict:
  """The generator's defaults; every probability and scale a user may want to change."""
  c = ml_collections.ConfigDict()
  c.num_roadgraph_samples = womd_spec.ROADGRAPH_SAMPLES_V1_0
  c.roadgraph_spacing_m = 1.0  # distance between consecutive roadgraph samples of a polyline
  # Map kinds and their sampling weights.
  c.map_weights = ml_collections.ConfigDict({
      "four_way_signal": 0.28, "four_way_stop": 0.14, "t_junction": 0.16,
      "residential": 0.22, "highway": 0.20})
  # Scene attributes (weights over the MLLM vocabulary words).
  c.weather_weights = ml_collections.ConfigDict({
      "SUNNY": 0.55, "RAINY": 0.2, "SNOWY": 0.08, "FOGGY": 0.1, "DARK": 0.07})
  c.time_of_day_weights = ml_collections.ConfigDict({"DAY": 0.6, "EVENING": 0.2, "NIGHT": 0.2})
  # Behaviour changes per weather: desired-speed factor and extra time headway (s).
  c.weather_speed_factor = ml_collections.ConfigDict({
      "SUNNY": 1.0, "RAINY": 0.78, "SNOWY": 0.62, "FOGGY": 0.82, "DARK": 0.9})
  c.weather_extra_headway_s = ml_collections.ConfigDict({
      "SUNNY": 0.0, "RAINY": 0.7, "SNOWY": 1.1, "FOGGY": 0.6, "DARK": 0.3})
  # Agents.
  c.vehicles_per_lane = (1, 5)  # min, max vehicles spawned on each approach lane
  c.pedestrian_count = (3, 16)  # per urban scene (night/bad weather scale it down)
  c.cyclist_probability = 0.5  # probability that a scene has cyclists
  c.emergency_vehicle_probability = 0.1  # per scene
  # Hidden plans that decide the near future; times are seconds after the current step (1 s).
  # A decision vehicle leads a lane that offers a manoeuvre (junction turn, U-turn, driveway,
  # lane change) and reaches its start decision_time_s after the current step, turning with
  # decision_turn_share or going straight; only its turn signal tells which.
  c.decision_vehicle_probability = 0.9  # per lane with a manoeuvre
  c.decision_turn_share = 0.55
  c.decision_time_s = (0.3, 3.0)
  c.decision_approach_speed_mps = (4.5, 8.0)  # steady approach to a green junction or a driveway
  c.no_signal_probability = 0.08  # drivers who turn or pull out without signalling
  c.stop_sign_wait_s = (0.8, 2.0)  # standing time at a stop sign (other vehicles)
  c.planned_slowdown_probability = 0.2  # per moving vehicle: hidden brake-then-slow plan
  c.slowdown_delay_s = (0.0, 2.0)  # the deceleration is commanded this long after the current step
  c.slowdown_brake_cue_share = 0.85  # ... with the brake lights on already at the current step
  c.slowdown_stop_share = 0.3  # planned slow-downs that end in a stop
  c.slowdown_speed_fraction = (0.2, 0.55)  # else the target speed, a fraction of the desired one
  c.lane_change_probability = 0.25  # per highway vehicle
  c.uturn_probability = 0.15  # per vehicle on an inner approach lane
  c.driveway_turn_probability = 0.12  # per residential vehicle on the curb lane
  c.pull_out_probability = 0.25  # per parked vehicle
  c.pull_out_delay_s = (0.3, 3.0)  # a pulling-out car is released this long after the current step
  c.pull_out_late_share = 0.25  # ... or, for this share, 3.5-8 s after (waiting for a gap)
  c.hazard_probability = 0.12  # per parked vehicle
  c.pedestrian_cross_probability = 0.6  # a pedestrian at a kerb crosses soon after the current step
  c.pedestrian_cross_delay_s = (0.3, 2.0)  # ... stepping off this long after the current step
  # Share of kerb pedestrians who face the road at the current step: of those who step off
  # soon, and of the others (the cue a camera sees; the decision itself stays hidden).
  c.kerb_look_share = (0.85, 0.15)
  c.micromobility_probability = 0.12
  # Sensor model (the SDC's view): range, occlusion dropout and random track dropouts.
  c.sensor_range_m = 75.0
  c.occlusion_min_distance_m = 12.0
  c.dropout_probability = 0.02  # per agent: one random short invalid span
  c.warmup_steps = 10  # simulated before the first recorded step, discarded
  # >= 0: every random choice that acts only after the current step (plan timings, the
  # sensor's later dropouts) drawn again with this seed, the history kept byte for byte
  # (`scene._reroll_future`); -1: each scene's own future.
  c.future_seed = -1
  c.max_targets = 8
  return c
