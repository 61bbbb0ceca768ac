"""A few hundred steps on one tiny batch drive the displacement error to near zero."""

import jax
import numpy as np
import optax
from flax import nnx

from pnf_jax.data.batch import BatchLayout
from pnf_jax.models import presets
from pnf_jax.models.factory import create_model
from pnf_jax.models.loss import compute_loss
from tests.models import helpers


def test_tiny_model_overfits_one_batch():
  layout = BatchLayout(num_targets=2, num_agents=3, num_history=3, num_future=6, num_polylines=2,
                       points_per_polyline=3, num_traffic_lights=1)
  config = presets.get_model_config("tiny")
  config.pnf.enabled = False
  batch = helpers.batch(seed=5, layout=layout, batch_size=1)
  batch.targets.valid[:] = True
  batch.scenario_valid[:] = True
  batch.targets.future_valid[:] = True
  graphdef, params, rest = nnx.split(create_model(config, layout, rngs=nnx.Rngs(0)),
                                     nnx.Param, ...)
  tx = optax.adam(3e-3)

  def loss_fn(p):
    pred = nnx.merge(graphdef, p, rest)(batch, deterministic=True)
    return compute_loss(pred, batch, config.loss)

  @jax.jit
  def train(params):
    def step(carry, _):
      p, opt = carry
      (_, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
      updates, opt = tx.update(g, opt, p)
      return (optax.apply_updates(p, updates), opt), metrics["min_ade"]
    (params, _), ade = jax.lax.scan(step, (params, tx.init(params)), None, length=400)
    return params, ade

  _, ade = train(params)
  ade = np.asarray(ade)
  assert ade[0] > 1.0  # the targets are metres away at the start
  assert ade[-1] < 0.1, ade[::50]
