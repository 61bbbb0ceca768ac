"""The encoder's tokens: per point / step (Wayformer), or pooled per polyline, agent and light
slot (`encoder.roadgraph_tokens`, `agent_tokens`, `traffic_light_tokens`)."""


import jax
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import womd_spec
from pnf_jax.models import encoder as encoder_lib
from tests.models import helpers


def _config(pooled: bool = True, fusion="early", **tokens):
  config = helpers.tiny_config()
  if pooled:
    config.encoder.roadgraph_tokens = "polylines"
    config.encoder.agent_tokens = "agents"
    config.encoder.traffic_light_tokens = "lights"
  config.encoder.update(tokens)
  config.encoder.fusion = fusion
  if fusion == "late":
    config.encoder.num_latents = 6
  return config


@pytest.fixture(scope="module")
def pooled():
  """A model with all three kinds of pooled tokens (one build serves every test here)."""
  return helpers.build(_config())


def _tokens(graphdef, state, batch):
  @jax.jit
  def tokens(state, batch):
    model = nnx.merge(graphdef, state)
    groups = model.tokenizer(batch_lib.flatten_targets(batch.agents),
                             batch_lib.flatten_targets(batch.roadgraph),
                             batch_lib.flatten_targets(batch.traffic_lights))
    return {g.name: (g.tokens, g.valid) for g in groups}
  return {k: (np.asarray(t), np.asarray(v)) for k, (t, v) in tokens(state, batch).items()}


def test_pooled_tokens_give_one_token_per_polyline_agent_and_light(pooled):
  graphdef, state = pooled
  layout = helpers.LAYOUT
  batch = helpers.batch(seed=1)
  batch.roadgraph.valid[0, 0, 1] = False  # polyline 1 of the first example: no valid point
  batch.agents.valid[0, 0, 2] = False  # agent 2 of the first example: no valid step
  batch.traffic_lights.valid[0, 0, :, 1] = False  # light slot 1 of the first example: empty
  e, d = 2 * layout.num_targets, helpers.tiny_config().d_model
  flat_valid = lambda x: np.asarray(x).reshape((e,) + x.shape[2:])  # noqa: E731
  groups = _tokens(graphdef, state, batch)

  road_tokens, road_valid = groups["roadgraph"]
  assert road_tokens.shape == (e, layout.num_polylines, 1, d)
  np.testing.assert_array_equal(road_valid[..., 0], flat_valid(batch.roadgraph.valid).any(-1))
  agent_tokens, agent_valid = groups["agents"]
  assert agent_tokens.shape == (e, layout.num_agents, 1, d)
  np.testing.assert_array_equal(agent_valid[..., 0], flat_valid(batch.agents.valid).any(-1))
  light_tokens, light_valid = groups["traffic_lights"]
  assert light_tokens.shape == (e, 1, layout.num_traffic_lights, d)
  np.testing.assert_array_equal(light_valid[:, 0], flat_valid(batch.traffic_lights.valid).any(1))

  # An empty polyline, agent or light slot is a zero, invalid token.
  for tokens, valid, index in ((road_tokens, road_valid, (0, 1, 0)),
                               (agent_tokens, agent_valid, (0, 2, 0)),
                               (light_tokens, light_valid, (0, 0, 1))):
    assert not valid[index]
    np.testing.assert_array_equal(tokens[index], 0.0)
    assert np.all(np.isfinite(tokens))


def test_unpooled_tokens_keep_one_token_per_point_and_step():
  graphdef, state = helpers.build(_config(pooled=False))
  layout = helpers.LAYOUT
  groups = _tokens(graphdef, state, helpers.batch(seed=1))
  d = helpers.tiny_config().d_model
  assert groups["agents"][0].shape[1:] == (layout.num_agents, layout.num_history, d)
  assert groups["roadgraph"][0].shape[1:] == (layout.num_polylines, layout.points_per_polyline, d)
  assert groups["traffic_lights"][0].shape[1:] == (layout.num_history,
                                                   layout.num_traffic_lights, d)


def test_pooled_tokens_hide_padding_and_read_every_valid_entry(pooled):
  graphdef, state = pooled
  batch = helpers.batch(seed=4)
  batch.roadgraph.valid[1, 0, 2] = False  # a polyline with no valid point
  batch.agents.valid[1, 0, 3] = False  # an agent with no valid step
  base = helpers.forward(graphdef, state, batch)
  assert np.all(np.isfinite(base.gmm)) and np.all(np.isfinite(base.mode_logits))
  scrambled = helpers.scramble_padding(batch, np.random.default_rng(3))
  moved = helpers.forward(graphdef, state, scrambled)
  np.testing.assert_allclose(moved.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(moved.mode_logits, base.mode_logits, rtol=1e-5, atol=1e-5)
  # A valid point, an interacting agent's valid step and a valid light state each still reach
  # the output through the pooling.
  fields = batch_lib.flatten(batch)
  for features, valid, first_index in (("roadgraph/features", "roadgraph/valid", 2),
                                       ("agents/features", "agents/valid", 3),
                                       ("traffic_lights/features", "traffic_lights/valid", 2)):
    where = np.argwhere(fields[valid])
    if features == "agents/features":
      where = where[where[:, 2] > 0]  # not the target itself (its prior moves every mode)
    b, t = where[0, :2]
    value = np.array(fields[features])
    value[tuple(where[0])] += 3.0
    changed = batch_lib.replace_fields(batch, {features: value})
    assert not np.allclose(helpers.forward(graphdef, state, changed).gmm[b, t], base.gmm[b, t]), \
        features
  # So do a valid point's type, an interacting agent's type and a valid light's state (ids in
  # the batch, their one-hots made in the model).
  for ids, valid, depth in (("roadgraph/type", "roadgraph/valid", womd_spec.NUM_ROADGRAPH_TYPES),
                            ("agents/type", "agents/valid", womd_spec.NUM_AGENT_TYPES),
                            ("traffic_lights/state", "traffic_lights/valid",
                             womd_spec.NUM_TRAFFIC_LIGHT_STATES)):
    where = np.argwhere(fields[valid])
    if ids == "agents/type":
      where = where[where[:, 2] > 0][:, :3]
    b, t = where[0, :2]
    value = np.array(fields[ids])
    value[tuple(where[0])] = (fields[ids][tuple(where[0])] + 2) % depth
    changed = batch_lib.replace_fields(batch, {ids: value})
    assert not np.allclose(helpers.forward(graphdef, state, changed).gmm[b, t], base.gmm[b, t]), \
        ids


def test_pooled_gradients_are_finite_with_empty_rows(pooled):
  graphdef, state = pooled
  batch = helpers.batch(seed=6)
  batch.roadgraph.valid[:, :, 0] = False  # every example's first polyline is empty
  batch.agents.valid[:, :, -1] = False  # and its last agent
  batch.traffic_lights.valid[:, :, :, 0] = False  # and its first light slot

  graphdef, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)

  def objective(params):
    pred = nnx.merge(graphdef, params, rest)(batch, deterministic=True)
    return (pred.gmm[..., :2] ** 2).mean() + (pred.mode_logits ** 2).mean()

  grads = jax.jit(jax.grad(objective))(params)
  assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
  for proj in ("polyline_proj", "agent_pool_proj", "light_pool_proj"):
    assert np.any(np.asarray(grads["tokenizer"][proj]["kernel"][...]) != 0), proj


def test_pooled_tokens_work_with_late_fusion():
  graphdef, state = helpers.build(_config(fusion="late"))
  out = helpers.forward(graphdef, state, helpers.batch(seed=2))
  assert np.all(np.isfinite(out.gmm)) and np.all(np.isfinite(out.mode_logits))


def test_polylines_work_with_factorized_fusion():
  graphdef, state = helpers.build(_config(pooled=False, fusion="factorized",
                                          roadgraph_tokens="polylines"))
  out = helpers.forward(graphdef, state, helpers.batch(seed=2))
  assert np.all(np.isfinite(out.gmm)) and np.all(np.isfinite(out.mode_logits))


def test_factorized_fusion_needs_per_step_agent_tokens():
  with pytest.raises(ValueError, match="agent_tokens='steps'"):
    helpers.build(_config(fusion="factorized"))


@pytest.mark.parametrize("key,bad", [("roadgraph_tokens", "segments"), ("agent_tokens", "tracks"),
                                     ("traffic_light_tokens", "slots")])
def test_unknown_token_kinds_fail_clearly(key, bad):
  assert encoder_lib.ROADGRAPH_TOKENS == ("points", "polylines")
  assert encoder_lib.AGENT_TOKENS == ("steps", "agents")
  assert encoder_lib.TRAFFIC_LIGHT_TOKENS == ("steps", "lights")
  with pytest.raises(ValueError, match=f"encoder.{key}='{bad}'"):
    helpers.build(_config(pooled=False, **{key: bad}))


def test_with_one_hot_appends_the_ids_one_hot():
  features = np.arange(12, dtype=np.float32).reshape(3, 4)
  ids = np.array([0, 20, -1], np.int8)
  got = np.asarray(encoder_lib.with_one_hot(features, ids, womd_spec.NUM_ROADGRAPH_TYPES))
  assert got.shape == (3, 4 + womd_spec.NUM_ROADGRAPH_TYPES) and got.dtype == np.float32
  np.testing.assert_array_equal(got[:, :4], features)
  want = np.zeros((3, womd_spec.NUM_ROADGRAPH_TYPES), np.float32)
  want[0, 0] = want[1, 20] = 1.0  # id -1 (none): no column set
  np.testing.assert_array_equal(got[:, 4:], want)
