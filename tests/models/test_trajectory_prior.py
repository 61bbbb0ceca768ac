"""The decoder's kinematic prior: mode means are offsets from a constant-velocity forecast."""

import jax
import numpy as np
import pytest

from pnf_jax.data import batch as batch_lib
from pnf_jax.models import trajectory_prior
from tests.models import helpers

_VX = batch_lib.AGENT_FEATURES.index("velocity_x")


def test_zero_offsets_give_the_constant_velocity_forecast():
  rng = np.random.default_rng(0)
  features = rng.normal(size=(3, 4, 5, len(batch_lib.AGENT_FEATURES))).astype(np.float32)
  raw = np.zeros((3, 2, 6, 5), np.float32)
  raw[..., 2:] = rng.normal(size=(3, 2, 6, 3))
  out = np.asarray(trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "constant_velocity", 10.0))
  velocity = features[:, 0, -1, _VX:_VX + 2]  # the target's, at the current step
  expected = velocity[:, None, None, :] * (0.1 * np.arange(1, 7))[None, None, :, None]
  np.testing.assert_allclose(out[..., :2], np.broadcast_to(expected, out[..., :2].shape),
                             rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(out[..., 2:], raw[..., 2:])  # scales and rho pass through


def test_offsets_are_scaled_and_none_is_the_raw_positions():
  raw = np.ones((1, 1, 2, 5), np.float32)
  features = np.zeros((1, 2, 3, len(batch_lib.AGENT_FEATURES)), np.float32)
  features[0, 0, -1, _VX] = 5.0
  cv = np.asarray(trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "constant_velocity", 2.0))
  np.testing.assert_allclose(cv[0, 0, :, 0], [2.0 + 0.5, 2.0 + 1.0])
  none = np.asarray(trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "none", 1.0))
  np.testing.assert_array_equal(none, raw)
  with pytest.raises(ValueError, match="trajectory_prior"):
    trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "constant_acceleration", 1.0)


def test_linear_growth_scales_each_offset_by_its_time():
  raw = np.ones((1, 1, 3, 5), np.float32)
  raw[..., 1] = -2.0
  features = np.zeros((1, 2, 3, len(batch_lib.AGENT_FEATURES)), np.float32)
  features[0, 0, -1, _VX] = 5.0
  out = np.asarray(trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "constant_velocity", 2.0,
                                                "linear"))
  t = 0.1 * np.arange(1, 4)
  np.testing.assert_allclose(out[0, 0, :, 0], 5.0 * t + 2.0 * t, rtol=1e-6)  # prior + 2 m/s
  np.testing.assert_allclose(out[0, 0, :, 1], -4.0 * t, rtol=1e-6)
  np.testing.assert_array_equal(out[..., 2:], raw[..., 2:])
  with pytest.raises(ValueError, match="offset_growth"):
    trajectory_prior.apply_prior(raw, features[:, 0, -1, _VX:_VX + 2], "constant_velocity", 1.0, "quadratic")


def test_a_model_with_a_silent_head_forecasts_constant_velocity():
  config = helpers.tiny_config(enabled=False)
  config.decoder.trajectory_prior = "constant_velocity"
  graphdef, state = helpers.build(config)
  silent = jax.tree_util.tree_map_with_path(
      lambda path, x: x * 0 if "trajectory_head" in jax.tree_util.keystr(path) else x, state)
  batch = helpers.batch(seed=1)
  means = np.asarray(helpers.forward(graphdef, silent, batch).gmm[..., :2])  # [B,T,K,F,2]
  velocity = batch.agents.features[:, :, 0, -1, _VX:_VX + 2]  # [B,T,2]
  steps = 0.1 * np.arange(1, means.shape[3] + 1)
  expected = velocity[:, :, None, None, :] * steps[None, None, None, :, None]
  np.testing.assert_allclose(means, np.broadcast_to(expected, means.shape), rtol=1e-5, atol=1e-5)
