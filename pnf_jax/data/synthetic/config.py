"""Knobs of the synthetic WOMD-format scene generator (`config.synthetic`)."""

from __future__ import annotations

import ml_collections

from pnf_jax.data import womd_spec

GENERATOR_VERSION = "pnf_jax-synthetic-1"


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
  c.planned_slowdown_probability = 0.15  # per moving vehicle: hidden brake-then-slow plan
  c.lane_change_probability = 0.25  # per highway vehicle
  c.turner_probability = 0.6  # per approach lane: a vehicle that turns soon after the current step
  c.uturn_probability = 0.15  # per vehicle on an inner approach lane
  c.driveway_turn_probability = 0.12  # per residential vehicle on the curb lane
  c.pull_out_probability = 0.25  # per parked vehicle
  c.hazard_probability = 0.12  # per parked vehicle
  c.pedestrian_cross_probability = 0.6  # a waiting pedestrian crosses soon after the current step
  c.micromobility_probability = 0.12
  # Sensor model (the SDC's view): range, occlusion dropout and random track dropouts.
  c.sensor_range_m = 75.0
  c.occlusion_min_distance_m = 12.0
  c.dropout_probability = 0.02  # per agent: one random short invalid span
  c.warmup_steps = 10  # simulated before the first recorded step, discarded
  c.max_targets = 8
  return c
