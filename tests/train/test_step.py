"""Optimizer schedule, and one jitted train step of the tiny model: updates, EMA, bf16."""

import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import nnx

from pnf_jax.train import step as step_lib
from pnf_jax.data.batch import BatchLayout, random_batch
from pnf_jax.mllm import vocab
from pnf_jax.models import factory, loss, presets

LAYOUT = BatchLayout(num_targets=2, num_agents=4, num_polylines=4, points_per_polyline=3,
                     agent_multihot_dim=vocab.AGENT_MULTIHOT_DIM,
                     scene_multihot_dim=vocab.SCENE_MULTIHOT_DIM)


def _train_config(**overrides):
  c = ml_collections.ConfigDict(dict(
      num_steps=100, learning_rate=1e-3, warmup_steps=10, lr_schedule="cosine",
      lr_end_fraction=0.01, lr_step_boundaries=[0.5, 0.8], lr_step_factor=0.1, adam_b1=0.9,
      adam_b2=0.999, weight_decay=0.01, grad_clip_norm=1.0))
  c.update(overrides)
  return c


def test_cosine_schedule_warms_up_then_decays_to_the_end_fraction():
  schedule = step_lib.make_schedule(_train_config())
  assert float(schedule(0)) == 0.0
  assert float(schedule(5)) == pytest.approx(5e-4)
  assert float(schedule(10)) == pytest.approx(1e-3)
  assert float(schedule(100)) == pytest.approx(1e-5)
  assert float(schedule(55)) < float(schedule(30))


def test_step_schedule_multiplies_at_fractions_of_the_run():
  schedule = step_lib.make_schedule(_train_config(lr_schedule="step"))
  assert float(schedule(5)) == pytest.approx(5e-4)
  assert float(schedule(49)) == pytest.approx(1e-3)
  assert float(schedule(51)) == pytest.approx(1e-4)
  assert float(schedule(81)) == pytest.approx(1e-5)


def test_unknown_schedule_is_an_error():
  with pytest.raises(ValueError, match="lr_schedule"):
    step_lib.make_schedule(_train_config(lr_schedule="linear"))


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_step_updates_params_and_ema(compute_dtype):
  model_config = presets.get_model_config("tiny")
  model = factory.create_model(model_config, LAYOUT, rngs=nnx.Rngs(0),
                               pnf_column_masks=vocab.column_masks(model_config.pnf.groups))
  tx, schedule = step_lib.make_optimizer(_train_config(warmup_steps=0))
  graphdef, state = step_lib.init_train_state(model, tx, use_ema=True)
  step = jax.jit(step_lib.make_train_step(
      graphdef, tx, schedule, functools.partial(loss.compute_loss, loss_config=model_config.loss),
      ema_decay=0.5, compute_dtype=compute_dtype))
  batch = random_batch(LAYOUT, 2, seed=0)
  new, metrics = step(state, batch)
  assert int(new.step) == 1
  assert np.isfinite(float(metrics["loss"])) and float(metrics["grad_norm"]) > 0
  assert float(metrics["learning_rate"]) == pytest.approx(1e-3)
  # The gates' opening is logged: closed at initialisation, over the batch's answered rows.
  assert model_config.pnf.enabled and float(metrics["pnf_agent_answered"]) > 0
  assert float(metrics["pnf_agent_gate"]) == 0.0 == float(metrics["pnf_scene_gate"])
  for old, p, e in zip(jax.tree.leaves(state.params), jax.tree.leaves(new.params),
                       jax.tree.leaves(new.ema_params)):
    assert p.dtype == jnp.float32  # master copy stays float32 whatever the compute dtype
    np.testing.assert_allclose(e, 0.5 * old + 0.5 * p, rtol=1e-6, atol=1e-7)
  moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.params),
                                                    jax.tree.leaves(new.params))]
  assert sum(moved) > len(moved) // 2
  assert new.eval_params() is new.ema_params


def test_step_runs_with_dropout():
  """Dropout draws from RNG state that the step must be allowed to update (nnx.merge copy)."""
  model_config = presets.get_model_config("tiny")
  model_config.dropout = 0.1
  model = factory.create_model(model_config, LAYOUT, rngs=nnx.Rngs(0),
                               pnf_column_masks=vocab.column_masks(model_config.pnf.groups))
  tx, schedule = step_lib.make_optimizer(_train_config(warmup_steps=0))
  graphdef, state = step_lib.init_train_state(model, tx, use_ema=False)
  step = jax.jit(step_lib.make_train_step(
      graphdef, tx, schedule, functools.partial(loss.compute_loss, loss_config=model_config.loss)))
  batch = random_batch(LAYOUT, 2, seed=0)
  state1, metrics1 = step(state, batch)
  state2, metrics2 = step(state1, batch)
  assert np.isfinite(float(metrics1["loss"])) and np.isfinite(float(metrics2["loss"]))
  # The RNG lives in the state: stepping from the same state is reproducible.
  _, again = step(state1, batch)
  assert float(again["loss"]) == float(metrics2["loss"])
