"""The encoder's roadgraph tokens (`encoder.roadgraph_tokens`): one per point or per polyline."""

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from pnf_jax.models import encoder as encoder_lib
from tests.models import helpers


def _config(roadgraph_tokens, fusion="early"):
  config = helpers.tiny_config()
  config.encoder.roadgraph_tokens = roadgraph_tokens
  config.encoder.fusion = fusion
  if fusion == "late":
    config.encoder.num_latents = 6
  return config


@pytest.fixture(scope="module")
def polylines():
  return helpers.build(_config("polylines"))


def test_polylines_give_one_token_per_polyline(polylines):
  graphdef, state = polylines
  batch = helpers.batch(seed=1)
  batch.roadgraph_valid[0, 0, 1] = False  # polyline 1 of the first example: no valid point
  layout = helpers.LAYOUT

  @jax.jit
  def tokens(state, batch):
    model = nnx.merge(graphdef, state)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    groups = model.tokenizer(flat(batch.agent_features), flat(batch.agent_valid),
                             flat(batch.roadgraph_features), flat(batch.roadgraph_valid),
                             flat(batch.traffic_light_features), flat(batch.traffic_light_valid))
    return {g.name: (g.tokens, g.valid) for g in groups}

  road_tokens, road_valid = tokens(state, batch)["roadgraph"]
  e = 2 * layout.num_targets
  assert road_tokens.shape == (e, layout.num_polylines, 1, helpers.tiny_config().d_model)
  np.testing.assert_array_equal(
      np.asarray(road_valid)[..., 0],
      np.asarray(batch.roadgraph_valid).reshape(e, layout.num_polylines, -1).any(-1))
  assert not road_valid[0, 1, 0]
  np.testing.assert_array_equal(np.asarray(road_tokens)[0, 1], 0.0)  # an empty polyline is zero
  assert np.all(np.isfinite(road_tokens))


def test_polylines_hide_padding_and_read_every_valid_point(polylines):
  graphdef, state = polylines
  batch = helpers.batch(seed=4)
  batch.roadgraph_valid[1, 0, 2] = False  # a polyline with no valid point
  base = helpers.forward(graphdef, state, batch)
  assert np.all(np.isfinite(base.gmm)) and np.all(np.isfinite(base.mode_logits))
  scrambled = helpers.scramble_padding(batch, np.random.default_rng(3))
  moved = helpers.forward(graphdef, state, scrambled)
  np.testing.assert_allclose(moved.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(moved.mode_logits, base.mode_logits, rtol=1e-5, atol=1e-5)
  # A valid point still reaches the output through the pooling.
  b, t, p, l = np.argwhere(batch.roadgraph_valid)[0]
  changed = dataclasses.replace(batch, roadgraph_features=np.array(batch.roadgraph_features))
  changed.roadgraph_features[b, t, p, l] += 3.0
  assert not np.allclose(helpers.forward(graphdef, state, changed).gmm[b, t], base.gmm[b, t])


def test_polyline_gradients_are_finite_with_empty_polylines(polylines):
  graphdef, state = polylines
  batch = helpers.batch(seed=6)
  batch.roadgraph_valid[:, :, 0] = False  # every example's first polyline is empty

  graphdef, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)

  def objective(params):
    pred = nnx.merge(graphdef, params, rest)(batch, deterministic=True)
    return (pred.gmm[..., :2] ** 2).mean() + (pred.mode_logits ** 2).mean()

  grads = jax.grad(objective)(params)
  leaves = jax.tree.leaves(grads)
  assert all(np.all(np.isfinite(g)) for g in leaves)
  assert np.any(np.asarray(grads["tokenizer"]["polyline_proj"]["kernel"][...]) != 0)


@pytest.mark.parametrize("fusion", ["late", "factorized"])
def test_polylines_work_with_every_fusion(fusion):
  graphdef, state = helpers.build(_config("polylines", fusion))
  out = helpers.forward(graphdef, state, helpers.batch(seed=2))
  assert np.all(np.isfinite(out.gmm)) and np.all(np.isfinite(out.mode_logits))


def test_unknown_roadgraph_tokens_fail_clearly():
  assert encoder_lib.ROADGRAPH_TOKENS == ("points", "polylines")
  with pytest.raises(ValueError, match="roadgraph_tokens"):
    helpers.build(_config("segments"))
