"""Mode aggregation from K modes to 6: clustering, probabilities, jit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pnf_jax.models import presets
from pnf_jax.models.aggregation import aggregate_modes, nms_select
from pnf_jax.models.outputs import Prediction


def _line(end_x, end_y, f=10):
  s = np.linspace(0, 1, f)[:, None]
  return s * np.array([end_x, end_y])


def _clustered_prediction():
  """K=12 modes: 5 near-duplicates of a straight path carry most of the mass."""
  trajs, logits = [], []
  for i in range(5):  # the straight cluster, within 0.5 m of each other at the end
    trajs.append(_line(30 + 0.1 * i, 0.0))
    logits.append(3.0)
  for j, (x, y) in enumerate([(20, 15), (20, -15), (10, 25), (5, -25), (0, 0), (40, 5), (25, 8)]):
    trajs.append(_line(x, y))
    logits.append(1.0 - 0.1 * j)
  gmm = np.zeros((1, 1, 12, 10, 5), np.float32)
  gmm[0, 0, :, :, :2] = np.stack(trajs)
  return Prediction(gmm=jnp.asarray(gmm), mode_logits=jnp.asarray([[logits]], jnp.float32))


@pytest.mark.parametrize("method", ["nms", "multipath"])
def test_aggregation_merges_duplicates_and_keeps_probability_mass(method):
  config = presets.get_model_config("tiny").aggregation
  config.method = method
  pred = _clustered_prediction()
  trajs, scores = jax.jit(functools.partial(aggregate_modes, agg_config=config))(pred)
  assert trajs.shape == (1, 1, 6, 10, 2) and scores.shape == (1, 1, 6)
  np.testing.assert_allclose(jnp.sum(scores), 1.0, rtol=1e-5)
  assert np.all(np.diff(np.asarray(scores[0, 0])) <= 1e-7)  # sorted, best first
  ends = np.asarray(trajs[0, 0, :, -1])
  # Only one output lies in the straight cluster (a truncation to the 6 most probable
  # modes would return 5 copies of it), and it carries the cluster's mass.
  in_cluster = np.linalg.norm(ends - np.array([30.2, 0.0]), axis=-1) < 1.0
  assert in_cluster.sum() == 1 and in_cluster[0]
  probs = jax.nn.softmax(pred.mode_logits[0, 0])
  assert scores[0, 0, 0] >= float(jnp.sum(probs[:5])) - 1e-5
  assert np.min(np.linalg.norm(ends[:, None] - ends[None], axis=-1) + 1e3 * np.eye(6)) > 2.0


def test_nms_fills_with_suppressed_modes_when_too_few_survive():
  ends = jnp.zeros((1, 8, 2)) + jnp.arange(8)[None, :, None] * 0.01  # all within the threshold
  probs = jax.nn.softmax(jnp.arange(8, dtype=jnp.float32))[None]
  picks = np.asarray(nms_select(ends, probs, 6, threshold=2.0))[0]
  assert picks[0] == 7 and len(set(picks.tolist())) == 6  # no repeats, best first


def test_an_unknown_method_fails_when_the_run_is_set_up_not_at_its_first_evaluation():
  from configs import womd_wayformer  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  config = womd_wayformer.get_config("tiny")
  config.model.aggregation.method = "multipth"
  with pytest.raises(ValueError, match="unknown aggregation method 'multipth'"):
    train.setup_run(config)
