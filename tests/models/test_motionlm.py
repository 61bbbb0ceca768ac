"""MotionLM: motion tokens, the causal mask, the KV cache, sampling masks, rollout modes, PnF."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import womd_spec
from pnf_jax.mllm import vocab
from pnf_jax.models import aggregation, factory, loss, motionlm, presets, summary
from pnf_jax.models.motion_tokens import MotionTokenizer
from tests.models import helpers

# 20 future steps at 10 Hz: 4 tokens of 0.5 s.
LAYOUT = dataclasses.replace(helpers.LAYOUT, num_future=20)


def _config(**pnf):
  config = presets.as_motionlm(helpers.tiny_config(**pnf))
  config.motionlm.num_layers, config.motionlm.num_rollouts = 1, 8
  return config


def _build(config, seed=0):
  return helpers.build(config, LAYOUT, seed)


@pytest.mark.parametrize("timing", [womd_spec.WOMD_TIMING, womd_spec.NUSCENES_TIMING])
def test_tokens_round_trip_exactly_on_the_grid(timing):
  tokens_of = MotionTokenizer.for_layout(13, 2.0, 0.5, timing.step_seconds, timing.num_future)
  assert tokens_of.num_steps == round(timing.num_future * timing.step_seconds / 0.5)
  assert tokens_of.num_actions == 169 and tokens_of.start_token == 169
  rng = np.random.default_rng(0)
  tokens = rng.integers(0, 169, (5, 2, tokens_of.num_steps))
  start, velocity = rng.normal(size=(5, 2, 2)) * 3, rng.normal(size=(5, 2, 2)) * 8
  at_tokens = tokens_of.detokenize(tokens, start, velocity)
  path = tokens_of.upsample(at_tokens, start)
  assert path.shape == (5, 2, timing.num_future, 2)
  np.testing.assert_array_equal(path[..., tokens_of.token_step_indices(), :], at_tokens)
  again, valid = tokens_of.tokenize(path, np.ones(path.shape[:-1], bool), start, velocity)
  np.testing.assert_array_equal(again, tokens)
  assert np.asarray(valid).all()


def test_greedy_tokens_stay_within_half_a_bin_and_skip_unknown_steps():
  tokens_of = MotionTokenizer.for_layout(13, 2.0, 0.5, 0.1, 80)
  t = np.arange(1, 81) * 0.1
  # A car at 12 m/s turning at 0.25 rad/s: a change of motion well inside the grid.
  heading = 0.25 * t
  path = np.stack([np.cumsum(12 * 0.1 * np.cos(heading)), np.cumsum(12 * 0.1 * np.sin(heading))],
                  -1)[None]
  valid = np.ones((1, 80), bool)
  valid[0, 40:45] = False  # an unknown stretch: its token step takes the centre action
  tokens, token_valid = tokens_of.tokenize(path, valid, np.zeros((1, 2)), np.array([[12.0, 0]]))
  assert not token_valid[0, 8] and token_valid[0, 7]
  assert int(tokens[0, 8]) == tokens_of.centre_action
  back = tokens_of.detokenize(tokens, np.zeros((1, 2)), np.array([[12.0, 0]]))
  error = np.abs(np.asarray(back) - path[:, tokens_of.token_step_indices()])
  assert error[0, np.asarray(token_valid[0])].max() <= tokens_of.bin_m / 2 + 1e-4


def test_the_mask_lets_a_step_read_every_agents_earlier_actions_only():
  mask = motionlm.causal_mask(3, 2)  # position s*2 + n holds agent n's action of step s-1
  assert mask[2 * 2 + 1, 1 * 2 + 0] and mask[2 * 2 + 1, 0]  # earlier inputs, any agent
  assert mask[2 * 2 + 1, 2 * 2 + 0] and mask[2 * 2 + 0, 2 * 2 + 1]  # this step's inputs
  assert not mask[1 * 2 + 0, 2 * 2 + 0] and not mask[1 * 2 + 1, 2 * 2 + 0]  # never later


def _decoder(num_agents):
  tokens_of = MotionTokenizer.for_layout(13, 2.0, 0.5, 0.1, 20)
  return motionlm.MotionDecoder(tokens_of, 16, 2, 32, 2, num_agents, dropout=0.0,
                                rngs=nnx.Rngs(1))


def test_a_step_logit_reads_every_agents_earlier_actions_and_no_later_one():
  decoder = _decoder(2)
  rng = np.random.default_rng(0)
  encoding = jnp.asarray(rng.normal(size=(3, 5, 16)), jnp.float32)
  state = jnp.asarray(rng.normal(size=(3, 2, 8)), jnp.float32)
  tokens = jnp.asarray(rng.integers(0, 169, (3, 2, 4)))
  graphdef, params = nnx.split(decoder)
  forward = jax.jit(lambda tokens: nnx.merge(graphdef, params).teacher_forced(
      encoding, state, tokens, deterministic=True))
  logits = forward(tokens)
  # Inputs are the previous step's actions: changing step 2's actions moves steps 3+ only.
  moved = forward(tokens.at[:, :, 2].set(7))
  np.testing.assert_allclose(moved[:, :, :3], logits[:, :, :3], atol=1e-5)
  assert not np.allclose(moved[:, :, 3], logits[:, :, 3], atol=1e-4)
  # Agent 1's action at step 1 reaches agent 0's prediction of step 2, not of step 1.
  other = forward(tokens.at[:, 1, 1].set(7))
  np.testing.assert_allclose(other[:, 0, :2], logits[:, 0, :2], atol=1e-5)
  assert not np.allclose(other[:, 0, 2], logits[:, 0, 2], atol=1e-4)


@pytest.mark.parametrize("temperature,top_k,top_p", [(1.0, 0, 1.0), (0.7, 20, 0.9)])
def test_the_cached_rollout_equals_the_uncached_one_token_for_token(temperature, top_k, top_p):
  decoder = _decoder(2)
  rng = np.random.default_rng(1)
  encoding = jnp.asarray(rng.normal(size=(3, 5, 16)), jnp.float32)
  state = jnp.asarray(rng.normal(size=(3, 2, 8)), jnp.float32)
  keys = jax.random.split(jax.random.key(4), 3)
  graphdef, params = nnx.split(decoder)

  @jax.jit
  def both(params):
    d = nnx.merge(graphdef, params)
    kw = dict(temperature=temperature, top_k=top_k, top_p=top_p)
    return (d.sample(encoding, state, keys, 6, kv_cache=True, **kw),
            d.sample(encoding, state, keys, 6, kv_cache=False, **kw))

  cached, uncached = both(params)
  assert cached.shape == (3, 6, 2, 4)
  np.testing.assert_array_equal(cached, uncached)
  assert len(np.unique(np.asarray(cached).reshape(18, 8), axis=0)) > 1  # rollouts differ


def test_top_k_and_nucleus_keep_exactly_their_actions():
  logits = jnp.log(jnp.asarray([[0.5, 0.2, 0.15, 0.1, 0.05]]))
  kept = lambda x: np.isfinite(np.asarray(x))[0].tolist()  # noqa: E731
  assert kept(motionlm.sampling_logits(logits, 1.0, 2, 1.0)) == [True, True, False, False, False]
  # Nucleus 0.8: 0.5 + 0.2 fall short, so 0.15 joins; the rest is out.
  assert kept(motionlm.sampling_logits(logits, 1.0, 0, 0.8)) == [True, True, True, False, False]
  assert kept(motionlm.sampling_logits(logits, 1.0, 0, 0.3)) == [True, False, False, False, False]
  # top_k first, then the nucleus of what is left (renormalised: 0.5/0.85, 0.2/0.85, ...).
  assert kept(motionlm.sampling_logits(logits, 1.0, 3, 0.6)) == [True, True, False, False, False]
  x = motionlm.sampling_logits(jnp.broadcast_to(logits, (4000, 5)), 1.0, 0, 0.8)
  drawn = motionlm.draw(x, jax.random.gumbel(jax.random.key(0), (4000, 5)), 1.0)
  counts = np.bincount(np.asarray(drawn), minlength=5)
  assert counts[3:].sum() == 0 and counts[2] > 0
  np.testing.assert_allclose(counts[:3] / 4000, np.array([0.5, 0.2, 0.15]) / 0.85, atol=0.03)
  with pytest.raises(ValueError, match="top_p"):
    motionlm.sampling_logits(logits, 1.0, 0, 0.0)


def test_rollout_modes_find_the_clusters_and_score_them_by_share():
  rng = np.random.default_rng(0)
  t = np.linspace(0.1, 1.0, 10)[:, None]
  ends = np.concatenate([np.tile([[20.0, 0.0]], (12, 1)), np.tile([[10.0, 8.0]], (4, 1))])
  ends = ends + rng.normal(size=ends.shape) * 0.3
  paths = jnp.asarray((ends[:, None] * t)[None], jnp.float32)  # [1,16,10,2]
  modes, mass = aggregation.rollout_modes(paths, 2, 2.5, 3)
  assert modes.shape == (1, 2, 10, 2)
  np.testing.assert_allclose(mass[0], [12 / 16, 4 / 16], rtol=1e-6)
  for mode, members in ((0, slice(0, 12)), (1, slice(12, 16))):
    np.testing.assert_allclose(modes[0, mode], np.mean(paths[0, members], axis=0), atol=1e-5)
  # More modes than clusters: the extra mode splits a cluster; the shares still sum to 1.
  modes, mass = aggregation.rollout_modes(paths, 3, 2.5, 3)
  np.testing.assert_allclose(np.sum(mass), 1.0, rtol=1e-6)
  assert np.all(np.diff(np.asarray(mass[0])) <= 0)


def test_forecast_is_a_prediction_of_scored_modes_and_the_loss_trains():
  config = _config()
  graphdef, state = _build(config)
  batch = helpers.batch(seed=2, layout=LAYOUT)
  split_graphdef, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)

  @jax.jit
  def run(params):
    model = nnx.merge(split_graphdef, params, rest)
    objective = lambda p: loss.token_loss(  # noqa: E731
        nnx.merge(split_graphdef, p, rest)(batch, deterministic=False), batch, config.loss)
    (value, metrics), grads = jax.value_and_grad(objective, has_aux=True)(params)
    return model.forecast(batch), value, metrics, grads

  prediction, value, metrics, grads = run(params)
  trajectories, scores = factory.output_modes_fn(config)(prediction)
  assert trajectories.shape == (2, 2, 6, 20, 2) and np.isfinite(trajectories).all()
  np.testing.assert_allclose(np.sum(scores, -1), 1.0, rtol=1e-5)
  assert np.isfinite(value) and 0 <= metrics["token_accuracy"] <= 1
  dead = [path for path, g in nnx.to_flat_state(grads)
          if not np.any(np.asarray(g[...])) and "pnf" not in map(str, path)]
  assert not dead, dead  # every decoder and encoder parameter gets a gradient


def test_zero_multihots_equal_motionlm_without_pnf():
  graphdef, state = _build(_config(enabled=True))
  state = helpers.opened_gates(state)
  base_graphdef, base_state = helpers.with_weights_of(_build(_config(enabled=False), seed=9),
                                                      state)
  batch = helpers.batch(seed=3, layout=LAYOUT)
  zero = batch_lib.replace_fields(batch, {
      "mllm/agent_multihot": np.zeros_like(batch.mllm.agent_multihot),
      "mllm/scene_multihot": np.zeros_like(batch.mllm.scene_multihot)})
  run = jax.jit(lambda g, s, b: nnx.merge(g, s)(b, deterministic=True).logits,
                static_argnums=0)
  without = run(base_graphdef, base_state, zero)
  np.testing.assert_allclose(run(graphdef, state, zero), without, rtol=1e-5, atol=1e-5)
  assert not np.allclose(run(graphdef, state, batch), without, atol=1e-4)  # answers reach it


@pytest.mark.parametrize("pnf", [True, False])
def test_the_summary_of_the_motionlm_config_ends_with_its_counts(pnf):
  from configs import womd_motionlm  # pylint: disable=g-import-not-at-top
  config = womd_motionlm.get_config("" if pnf else "baseline")
  layout = summary.preset_layout("paper", vocab.multihot_dims(pnf))
  table = summary.format_table(summary.abstract_model(config.model, layout))
  total, pnf_params = map(int, re.fullmatch(r"total_params=(\d+) pnf_params=(\d+)",
                                            table.splitlines()[-1]).groups())
  assert total > 1_000_000 and (pnf_params > 0) == pnf
  assert "decoder/layers" in table and "encoder/" in table


def test_the_steps_keep_the_targets_float32_under_bfloat16():
  from pnf_jax.train import step  # pylint: disable=g-import-not-at-top
  batch = helpers.batch(seed=1, layout=LAYOUT)
  cast = step._model_inputs(batch, jnp.bfloat16)  # pylint: disable=protected-access
  assert cast.agents.features.dtype == jnp.bfloat16
  assert cast.targets.future_xy.dtype == np.float32
  np.testing.assert_array_equal(cast.targets.future_xy, batch.targets.future_xy)


def test_pair_frames_agree_with_the_global_transform():
  from pnf_jax.data import frames  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(3)
  origin = rng.normal(size=(2, 4, 2)) * 300
  heading = rng.uniform(-np.pi, np.pi, (2, 4))
  pair = motionlm._PairFrame.of(jnp.asarray(origin, jnp.float32),  # pylint: disable=protected-access
                                jnp.asarray(heading, jnp.float32))
  points = rng.normal(size=(2, 2, 5, 2)) * 20  # [B,P,F,2] in the second targets' frames
  world = frames.to_global(points, origin[:, 1::2], heading[:, 1::2], np, np.float64)
  c, s = np.cos(heading[:, 0::2])[..., None], np.sin(heading[:, 0::2])[..., None]
  d = world - origin[:, 0::2, None]
  want = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
  got = pair.to_first(jnp.asarray(points, jnp.float32))
  np.testing.assert_allclose(got, want, atol=2e-3)
  np.testing.assert_allclose(pair.from_first(got), points, atol=2e-3)


def test_joint_pairs_decode_the_second_target_in_the_first_targets_frame():
  """Every target at constant velocity in its own frame: in joint mode the second target's
  state and future, moved into its partner's frame, still tokenise to constant velocity (the
  centre action) only if position, heading and velocity are all moved alike."""
  config = _config()
  config.motionlm.joint_pairs = True
  graphdef, state = _build(config)
  batch = helpers.batch(seed=4, layout=LAYOUT)
  rng = np.random.default_rng(4)
  velocity = rng.normal(size=(2, 2, 2)).astype(np.float32) * 5
  steps = (np.arange(1, 21, dtype=np.float32) * 0.1)[:, None]
  features = np.array(batch.agents.features)
  features[:, :, 0, -1, :6] = np.concatenate(
      [np.zeros((2, 2, 2)), np.ones((2, 2, 1)), np.zeros((2, 2, 1)), velocity], -1)
  batch = batch_lib.replace_fields(batch, {
      "agents/features": features,
      "targets/future_xy": (velocity[:, :, None] * steps).astype(np.float32),
      "targets/future_valid": np.ones((2, 2, 20), bool),
      "targets/valid": np.ones((2, 2), bool), "scenario_valid": np.ones(2, bool),
      "targets/frame_origin": rng.normal(size=(2, 2, 2)).astype(np.float32) * 50,
      "targets/frame_heading": rng.uniform(-3, 3, (2, 2)).astype(np.float32)})

  out = jax.jit(lambda state: nnx.merge(graphdef, state)(batch, deterministic=True))(state)
  centre = motionlm.MotionTokenizer.for_layout(13, 2.0, 0.5, 0.1, 20).centre_action
  assert out.logits.shape == (2, 2, 1, 4, 169) and np.isfinite(out.logits).all()
  assert np.all(np.asarray(out.tokens) == centre)
  # Rollouts of constant velocity (the decoder's draws replaced by the centre action; the
  # N = 2 sampling itself is tested above) come back to each target's frame as its future.
  model = nnx.merge(graphdef, state)
  model.encode = lambda batch, deterministic: None  # noqa: E731
  model.decoder.sample = lambda encoding, now, keys, r, **kw: jnp.full(  # noqa: E731
      (now.shape[0], r, 2, 4), centre, jnp.int32)
  np.testing.assert_allclose(model.rollouts(batch), np.broadcast_to(
      batch.targets.future_xy.reshape(4, 1, 20, 2), (4, 8, 20, 2)), atol=2e-3)
