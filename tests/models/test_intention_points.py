"""Intention points: the k-means fit, the anchored decoder queries and the MTR mode assignment."""

import threading
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import womd_spec
from pnf_jax.models import intention_points as ip
from pnf_jax.models.loss import compute_loss, nearest_point_mode
from tests.models import helpers

K = helpers.tiny_config().decoder.num_modes


def _blobs(centres, n, rng, spread=0.3):
  return np.concatenate([c + spread * rng.normal(size=(n, 2)) for c in centres])


def test_kmeans_finds_separated_clusters_and_repeats_when_too_few():
  rng = np.random.default_rng(0)
  centres = np.array([[0.0, 0.0], [30.0, 2.0], [15.0, -20.0]])
  found = ip.kmeans(_blobs(centres, 200, rng), 3, seed=0)
  # Every true centre has a found centre within 0.2 m (in some order).
  assert np.max(np.min(np.linalg.norm(centres[:, None] - found[None], axis=-1), axis=1)) < 0.2
  few = np.array([[1.0, 2.0], [3.0, 4.0]])
  np.testing.assert_array_equal(ip.kmeans(few, 5, seed=0), few[[0, 1, 0, 1, 0]])
  with pytest.raises(ValueError, match="no points"):
    ip.kmeans(np.zeros((0, 2)), 3, seed=0)


def test_fit_is_per_type_and_pools_types_with_too_few_endpoints():
  rng = np.random.default_rng(1)
  vehicles = _blobs(np.array([[40.0, 0.0], [20.0, 15.0]]), 100, rng)
  pedestrians = _blobs(np.array([[5.0, 0.0], [0.0, 4.0]]), 100, rng)
  cyclists = np.array([[10.0, 0.0]])  # one: too few for its own clusters
  xy = np.concatenate([vehicles, pedestrians, cyclists])
  kinds = np.array([1] * len(vehicles) + [2] * len(pedestrians) + [3])
  points = ip.fit(xy, kinds, 2, seed=0, min_per_type=8)
  assert points.shape == (womd_spec.NUM_AGENT_TYPES, 2, 2) and points.dtype == np.float32
  assert np.sort(points[1, :, 0]).round(0).tolist() == [20.0, 40.0]
  assert np.sort(points[2, :, 0]).round(0).tolist() == [0.0, 5.0]
  pooled = ip.kmeans(xy, 2, seed=0)
  for c in (0, 3, 4):
    np.testing.assert_array_equal(points[c], pooled)
  np.testing.assert_array_equal(points, ip.fit(xy, kinds, 2, seed=0, min_per_type=8))


def _fake_batch(xy_last, final_valid, target_valid, kinds, scenario_valid):
  b, t = target_valid.shape
  future = np.zeros((b, t, 3, 2), np.float32)
  future[:, :, -1] = xy_last
  valid = np.ones((b, t, 3), bool)
  valid[:, :, -1] = final_valid
  targets = types.SimpleNamespace(future_xy=future, future_valid=valid, valid=target_valid,
                                  type=kinds)
  return types.SimpleNamespace(targets=targets, scenario_valid=scenario_valid)


def test_fit_from_batches_uses_only_supervised_final_positions():
  xy = np.arange(2 * 2 * 2, dtype=np.float32).reshape(2, 2, 2)
  batch = _fake_batch(xy, final_valid=np.array([[True, False], [True, True]]),
                      target_valid=np.array([[True, True], [True, False]]),
                      kinds=np.array([[1, 2], [2, 1]], np.int32),
                      scenario_valid=np.array([True, True]))
  got, kinds = ip.final_positions(batch)
  np.testing.assert_array_equal(got, [xy[0, 0], xy[1, 0]])
  np.testing.assert_array_equal(kinds, [1, 2])
  points, used = ip.fit_from_batches([batch, batch, batch], 2, num_endpoints=3)
  assert used == 3 and points.shape == (womd_spec.NUM_AGENT_TYPES, 2, 2)
  empty = _fake_batch(xy, np.zeros((2, 2), bool), np.ones((2, 2), bool),
                      np.ones((2, 2), np.int32), np.ones(2, bool))
  with pytest.raises(ValueError, match="no target with a valid final"):
    ip.fit_from_batches([empty], 2, num_endpoints=10)


def test_points_per_target_type():
  points = jnp.arange(womd_spec.NUM_AGENT_TYPES * 2 * 2, dtype=jnp.float32).reshape(-1, 2, 2)
  got = ip.for_targets(points, jnp.array([2, 1, 7, -1]))
  np.testing.assert_array_equal(got, points[jnp.array([2, 1, 0, 0])])


def test_nearest_point_mode_falls_back_where_the_last_step_is_unsupervised():
  points = jnp.array([[[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]] * 2])  # [1,2,3,2]
  future = jnp.zeros((1, 2, 4, 2)).at[:, :, -1].set(jnp.array([[9.0, 1.0], [1.0, 8.0]]))
  weights = jnp.ones((1, 2, 4)).at[0, 1, -1].set(0.0)
  got = nearest_point_mode(points, future, weights, fallback=jnp.array([[2, 0]]))
  np.testing.assert_array_equal(got, [[1, 0]])


def _anchored_config(assignment="intention_point"):
  config = helpers.tiny_config()
  config.decoder.intention_points = "kmeans"
  config.loss.mode_assignment = assignment
  return config


def test_anchored_model_keeps_points_out_of_the_params_and_reports_them():
  config = _anchored_config()
  rng = np.random.default_rng(2)
  points = rng.normal(size=(womd_spec.NUM_AGENT_TYPES, K, 2)).astype(np.float32) * 20
  model = helpers.create_model(config, helpers.LAYOUT, rngs=nnx.Rngs(0), intention_points=points)
  _, params, _ = nnx.split(model, nnx.Param, ...)
  stored = jax.tree.leaves(nnx.state(model, ip.IntentionPoints))
  assert len(stored) == 1 and np.array_equal(stored[0], points)
  assert not any(leaf.shape == points.shape for leaf in jax.tree.leaves(params))
  batch = helpers.batch(3)
  prediction = helpers.forward(*nnx.split(model), batch)
  np.testing.assert_array_equal(prediction.intention_points, points[batch.targets.type])
  # The points change the queries, so the forecasts.
  moved = helpers.create_model(config, helpers.LAYOUT, rngs=nnx.Rngs(0),
                               intention_points=points + 5.0)
  g2, s2 = nnx.split(moved)
  assert not np.allclose(helpers.forward(g2, s2, batch).gmm, prediction.gmm)
  # Without points (a checkpoint will fill them) the state has the same structure.
  blank = helpers.create_model(config, helpers.LAYOUT, rngs=nnx.Rngs(0))
  assert (jax.tree.structure(nnx.state(blank)) == jax.tree.structure(nnx.state(model)))


def test_the_mode_trained_is_the_one_whose_point_is_nearest_the_end():
  config = _anchored_config()
  batch = helpers.batch(4)
  batch.targets.future_valid[:] = True
  batch.targets.valid[:] = True
  batch.scenario_valid[:] = True
  points = np.zeros((womd_spec.NUM_AGENT_TYPES, K, 2), np.float32)
  points[:, :, 0] = np.arange(K) * 100.0  # mode 0's point is at the origin, the rest far away
  graphdef, state = nnx.split(helpers.create_model(config, helpers.LAYOUT, rngs=nnx.Rngs(0),
                                                   intention_points=points))
  prediction = helpers.forward(graphdef, state, batch)
  batch.targets.future_xy[:] = 0.5  # ends near mode 0's point
  _, metrics = compute_loss(prediction, batch, config.loss)
  ce = -jax.nn.log_softmax(prediction.mode_logits, -1)[..., 0]
  np.testing.assert_allclose(metrics["classification"], jnp.mean(ce), rtol=1e-5)
  trajectory = config.loss.copy_and_resolve_references()
  trajectory.mode_assignment = "closest_trajectory"
  assert np.isfinite(compute_loss(prediction, batch, trajectory)[0])
  plain = helpers.forward(*helpers.build(helpers.tiny_config()), batch)
  with pytest.raises(ValueError, match="needs a decoder with intention points"):
    compute_loss(plain, batch, config.loss)
  trajectory.mode_assignment = "nearest"
  with pytest.raises(ValueError, match="mode_assignment"):
    compute_loss(prediction, batch, trajectory)


def test_cached_fits_once_per_settings_and_refits_a_bad_file(tmp_path):
  k = 3
  calls = []

  def fit_points():
    calls.append(1)
    return np.full((womd_spec.NUM_AGENT_TYPES, k, 2), float(len(calls)), np.float32)

  settings = dict(files=[("a.tfrecord", 10)], seed=0)
  first, hit = ip.cached(str(tmp_path), settings, k, fit_points)
  assert not hit and len(calls) == 1
  again, hit = ip.cached(str(tmp_path), dict(settings), k, fit_points)
  assert hit and len(calls) == 1
  np.testing.assert_array_equal(again, first)
  # Other settings (here the seed) get their own fit, the first one stays.
  other, hit = ip.cached(str(tmp_path), dict(settings, seed=1), k, fit_points)
  assert not hit and len(calls) == 2 and other[0, 0, 0] == 2.0
  assert ip.cached(str(tmp_path), settings, k, fit_points)[1]
  # A file with NaN, of the wrong shape (other K) or unreadable is refitted, not used.
  (path,) = [p for p in tmp_path.iterdir() if "intention_points_" in p.name
             and np.load(p)[0, 0, 0] == 1.0]
  np.save(path, np.full((womd_spec.NUM_AGENT_TYPES, k, 2), np.nan, np.float32))
  refit, hit = ip.cached(str(tmp_path), settings, k, fit_points)
  assert not hit and np.isfinite(refit).all() and len(calls) == 3
  for bad in (np.zeros((womd_spec.NUM_AGENT_TYPES, k + 1, 2), np.float32), None):
    if bad is None:
      path.write_bytes(b"not an npy file")  # e.g. a foreign or damaged file
    else:
      np.save(path, bad)
    refit, hit = ip.cached(str(tmp_path), settings, k, fit_points)
    assert not hit and refit.shape == (womd_spec.NUM_AGENT_TYPES, k, 2)
  assert len(calls) == 5
  assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_runs_asking_at_once_fit_once(tmp_path):
  k, calls = 2, []

  def slow_fit():
    calls.append(1)
    time.sleep(0.3)  # long enough for the other thread to ask meanwhile
    return np.ones((womd_spec.NUM_AGENT_TYPES, k, 2), np.float32)

  results = []
  threads = [threading.Thread(target=lambda: results.append(
      ip.cached(str(tmp_path), {"seed": 0}, k, slow_fit))) for _ in range(2)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert len(calls) == 1 and sorted(hit for _, hit in results) == [False, True]
  np.testing.assert_array_equal(results[0][0], results[1][0])
