"""The WTA GMM loss: closed form, winner choice and NaN safety on edge-case batches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import multivariate_normal

from pnf_jax.data import batch as batch_lib
from pnf_jax.data.batch import BatchLayout, random_batch, zeros_batch
from pnf_jax.models import presets
from pnf_jax.models.loss import compute_loss, gaussian_nll
from pnf_jax.models.outputs import Prediction

CONFIG = presets.get_model_config("tiny").loss
LAYOUT = BatchLayout(num_targets=2, num_agents=2, num_history=2, num_future=5, num_polylines=1,
                     points_per_polyline=1, num_traffic_lights=1)


def _prediction(rng, b=2, k=3):
  gmm = rng.normal(size=(b, LAYOUT.num_targets, k, LAYOUT.num_future, 5)).astype(np.float32)
  gmm[..., 2:4] *= 0.3
  gmm[..., 4] = np.tanh(gmm[..., 4])
  return Prediction(gmm=jnp.asarray(gmm), mode_logits=jnp.asarray(rng.normal(size=gmm.shape[:3])))


def _fully_valid_batch(seed):
  """Every target real, every future step valid."""
  batch = random_batch(LAYOUT, 2, seed=seed)
  batch.targets.future_valid[:] = True
  batch.targets.valid[:] = True
  batch.scenario_valid[:] = True
  return batch


def test_nll_matches_the_bivariate_normal_density():
  rng = np.random.default_rng(0)
  step = np.array([0.3, -1.2, 0.4, -0.2, 0.35], np.float32)
  xy = rng.normal(size=2).astype(np.float32)
  sx, sy, rho = np.exp(step[2]), np.exp(step[3]), step[4]
  cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
  want = -multivariate_normal.logpdf(xy, step[:2], cov) - np.log(2 * np.pi)
  np.testing.assert_allclose(gaussian_nll(jnp.asarray(step), jnp.asarray(xy), CONFIG), want,
                             rtol=1e-5)


def test_winner_is_the_closest_mode_and_loss_averages_valid_targets():
  rng = np.random.default_rng(1)
  batch = _fully_valid_batch(seed=1)
  pred = _prediction(rng)
  gmm = np.array(pred.gmm)
  gmm[:, :, 1, :, :2] = batch.targets.future_xy + 0.01  # mode 1 sits on the ground truth
  pred = Prediction(gmm=jnp.asarray(gmm), mode_logits=pred.mode_logits)
  loss, metrics = compute_loss(pred, batch, CONFIG)
  nll = gaussian_nll(jnp.asarray(gmm[:, :, 1]), jnp.asarray(batch.targets.future_xy), CONFIG)
  ce = -jax.nn.log_softmax(pred.mode_logits, -1)[..., 1]
  assert CONFIG.nll_reduction == "mean"  # the default: per valid step
  np.testing.assert_allclose(loss, jnp.mean(nll.mean(-1) + ce), rtol=1e-5)
  assert metrics["min_ade"] < 0.02 and metrics["num_targets"] == 4
  summed = CONFIG.copy_and_resolve_references()
  summed.nll_reduction = "sum"
  np.testing.assert_allclose(compute_loss(pred, batch, summed)[0], jnp.mean(nll.sum(-1) + ce),
                             rtol=1e-5)
  # A target with fewer valid steps: the mean is over its own valid steps only.
  batch.targets.future_valid[0, 0, 2:] = False
  weights = batch.targets.future_valid.astype(np.float32)
  want = (nll * weights).sum(-1) / weights.sum(-1)
  np.testing.assert_allclose(compute_loss(pred, batch, CONFIG)[0], jnp.mean(want + ce), rtol=1e-5)
  summed.nll_reduction = "median"
  with pytest.raises(ValueError, match="nll_reduction"):
    compute_loss(pred, batch, summed)


def test_edge_case_batches_give_finite_loss_and_gradients():
  rng = np.random.default_rng(2)
  one_step = random_batch(LAYOUT, 2, seed=2)
  one_step.targets.future_valid[:] = False
  one_step.targets.future_valid[0, 0, 3] = True  # a single valid future step overall
  one_step.targets.future_xy[~one_step.targets.future_valid] = np.nan  # padding may be garbage
  padding = zeros_batch(LAYOUT, 2)  # all-invalid rows (a padded final eval batch)
  pred = _prediction(rng)
  big = dataclasses.replace(pred, gmm=pred.gmm.at[..., 2:4].set(-50.0))  # sigma beyond the clip
  grad = jax.jit(jax.value_and_grad(lambda p, b: compute_loss(p, b, CONFIG)[0]))
  for p, b in ((pred, one_step), (pred, padding), (big, one_step)):
    value, g = grad(p, b)
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))
  assert grad(pred, padding)[0] == 0.0
  _, metrics = compute_loss(pred, one_step, CONFIG)
  assert metrics["num_targets"] == 1 and np.isfinite(metrics["min_fde"])


def test_soft_classification_target_spreads_the_label_over_near_modes():
  rng = np.random.default_rng(3)
  batch = _fully_valid_batch(seed=3)
  pred = _prediction(rng)
  gmm = np.array(pred.gmm)
  gmm[:, :, 0, :, :2] = batch.targets.future_xy  # mode 0 on the ground truth
  gmm[:, :, 1, :, :2] = batch.targets.future_xy + np.array([0.6, 0.8])  # 1 m away
  gmm[:, :, 2, :, :2] = batch.targets.future_xy + 50.0  # far
  pred = Prediction(gmm=jnp.asarray(gmm), mode_logits=pred.mode_logits)
  soft = CONFIG.copy_and_resolve_references()
  soft.classification_target, soft.soft_target_temperature_m = "soft", 1.0
  _, metrics = compute_loss(pred, batch, soft)
  log_p = jax.nn.log_softmax(pred.mode_logits, -1)
  q = jax.nn.softmax(-jnp.array([0.0, 1.0, 50 * np.sqrt(2)]))  # displacements 0, 1, 70.7 m
  np.testing.assert_allclose(metrics["classification"], jnp.mean(-(log_p * q).sum(-1)),
                             rtol=1e-4)
  soft.soft_target_temperature_m = 1e-4  # a cold target is the winner's one-hot
  np.testing.assert_allclose(compute_loss(pred, batch, soft)[1]["classification"],
                             compute_loss(pred, batch, CONFIG)[1]["classification"], rtol=1e-5)
  soft.classification_target = "mixture"
  with pytest.raises(ValueError, match="classification_target"):
    compute_loss(pred, batch, soft)


def test_type_weights_give_the_weighted_mean_of_the_targets_losses():
  rng = np.random.default_rng(7)
  batch = _fully_valid_batch(seed=7)
  batch.targets.type[:] = [[1, 2], [3, 1]]
  pred = _prediction(rng)

  def alone(b, t):  # the loss of one target on its own
    single = batch_lib.replace_fields(batch, {"targets/valid": np.zeros_like(batch.targets.valid)})
    single.targets.valid[b, t] = True
    return float(compute_loss(pred, single, CONFIG)[0])

  per_target = np.array([[alone(b, t) for t in range(2)] for b in range(2)])
  weights = {1: 1.0, 2: 3.0, 3: 0.5}
  config = CONFIG.copy_and_resolve_references()
  config.type_weights = (weights[1], weights[2], weights[3])
  w = np.vectorize(weights.get)(batch.targets.type)
  loss, metrics = compute_loss(pred, batch, config)
  np.testing.assert_allclose(loss, (w * per_target).sum() / w.sum(), rtol=1e-5)
  # Equal weights are the plain mean; the reported metrics are never weighted.
  np.testing.assert_allclose(compute_loss(pred, batch, CONFIG)[0], per_target.mean(), rtol=1e-5)
  np.testing.assert_allclose(metrics["min_ade"], compute_loss(pred, batch, CONFIG)[1]["min_ade"])
  config.type_weights = (1.0, -1.0, 1.0)
  with pytest.raises(ValueError, match="type_weights"):
    compute_loss(pred, batch, config)
