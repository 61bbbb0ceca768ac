"""PnF fusion: zero multi-hots reduce to the baseline; gains; group masking; size overhead."""

import dataclasses
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.mllm import vocab
from pnf_jax.models import presets
from pnf_jax.models.summary import abstract_model, preset_layout, total_and_pnf
from tests.models import helpers


def _baseline_with_same_weights(pnf_graphdef, pnf_state):
  """The same model without PnF, its weights copied from the PnF model."""
  del pnf_graphdef
  return helpers.with_weights_of(helpers.build(helpers.tiny_config(enabled=False), seed=123),
                                 pnf_state)


@pytest.mark.parametrize("gain", ["learned", "constant"])
def test_the_gate_starts_closed_and_opens_under_the_gradient(gain):
  """At initialisation a +PnF model equals its baseline even with answers, and the loss
  gradient reaches the gate parameters, so training can open them."""
  graphdef, state = helpers.build(helpers.tiny_config(enabled=True, gain=gain))
  base_graphdef, base_state = _baseline_with_same_weights(graphdef, state)
  batch = helpers.batch(seed=5)
  np.testing.assert_allclose(helpers.forward(graphdef, state, batch).gmm,
                             helpers.forward(base_graphdef, base_state, batch).gmm,
                             rtol=1e-5, atol=1e-5)
  split_graphdef, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)
  def loss(p):
    out = nnx.merge(split_graphdef, p, rest)(batch, deterministic=True)
    return jnp.mean(out.gmm[..., :2] ** 2) + jnp.mean(out.mode_logits ** 2)
  grads = nnx.to_flat_state(jax.jit(jax.grad(loss))(params))
  gate = [np.abs(np.asarray(v[...])).sum() for path, v in grads
          if "pnf" in map(str, path) and "gain" in map(str, path)]
  assert gate and sum(gate) > 0, grads


@pytest.mark.parametrize("gain", ["learned", "constant", "none"])
def test_zero_multihots_equal_the_model_without_pnf(gain):
  graphdef, state = helpers.build(helpers.tiny_config(enabled=True, gain=gain))
  state = helpers.opened_gates(state)
  base_graphdef, base_state = _baseline_with_same_weights(graphdef, state)
  batch = helpers.batch(seed=3)
  zero = batch_lib.replace_fields(batch, {
      "mllm/agent_multihot": np.zeros_like(batch.mllm.agent_multihot),
      "mllm/scene_multihot": np.zeros_like(batch.mllm.scene_multihot)})
  with_pnf = helpers.forward(graphdef, state, zero)
  without = helpers.forward(base_graphdef, base_state, zero)
  np.testing.assert_allclose(with_pnf.gmm, without.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(with_pnf.mode_logits, without.mode_logits, rtol=1e-5, atol=1e-5)
  # ... while real answers do change the forecast (the plug-in is connected).
  answered = helpers.forward(graphdef, state, batch)
  assert not np.allclose(answered.gmm, without.gmm, atol=1e-4)


def test_disabled_groups_are_masked_out():
  groups = [g for g in vocab.GROUPS if g != "signal"]
  graphdef, state = helpers.build(helpers.tiny_config(enabled=True, groups=groups))
  state = helpers.opened_gates(state)
  batch = helpers.batch(seed=4)
  base = helpers.forward(graphdef, state, batch)
  signal = batch_lib.replace_fields(batch, {"mllm/agent_multihot":
                                            np.array(batch.mllm.agent_multihot)})
  signal.mllm.agent_multihot[..., vocab.agent_group_columns("signal")] = 1.0
  np.testing.assert_allclose(helpers.forward(graphdef, state, signal).gmm, base.gmm, atol=1e-6)
  typed = batch_lib.replace_fields(batch, {"mllm/agent_multihot":
                                           np.array(batch.mllm.agent_multihot)})
  typed.mllm.agent_multihot[..., vocab.agent_group_columns("type")] = 1.0
  assert not np.allclose(helpers.forward(graphdef, state, typed).gmm, base.gmm, atol=1e-4)


def test_pnf_overhead_of_the_paper_model_is_small():
  """Through tools/model_summary.py, whose last line users (and this test) parse."""
  root = pathlib.Path(__file__).resolve().parents[2]
  out = subprocess.run([sys.executable, str(root / "tools" / "model_summary.py"), "--preset=paper"],
                       check=True, capture_output=True, text=True, cwd=root).stdout
  last = dict(kv.split("=") for kv in out.strip().splitlines()[-1].split())
  total, pnf = int(last["total_params"]), int(last["pnf_params"])
  config = presets.get_model_config("paper")
  assert (total, pnf) == total_and_pnf(abstract_model(config, preset_layout("paper", vocab.multihot_dims(config.pnf.enabled))))
  assert pnf > 0
  assert pnf / (total - pnf) < 0.005, (total, pnf)


def test_width_mismatch_with_the_vocabulary_is_a_clear_error():
  layout = dataclasses.replace(helpers.LAYOUT, agent_multihot_dim=vocab.AGENT_MULTIHOT_DIM + 1)
  with pytest.raises(ValueError, match="agent_multihot_dim"):
    helpers.build(helpers.tiny_config(enabled=True), layout=layout)


@pytest.mark.parametrize("gain", ["learned", "constant"])
def test_initial_gain_sets_alpha_at_initialisation(gain):
  from pnf_jax.models.pnf import Gain  # pylint: disable=g-import-not-at-top
  z = jax.random.normal(jax.random.key(0), (3, 5, 16))
  closed = Gain(gain, 16, 4, rngs=nnx.Rngs(0))
  half = Gain(gain, 16, 4, initial_gain=0.5, rngs=nnx.Rngs(0))
  np.testing.assert_allclose(closed(z), 0.0, atol=1e-7)
  np.testing.assert_allclose(half(z), 0.5, rtol=1e-6)
  with pytest.raises(ValueError, match="initial_gain"):
    Gain(gain, 16, 4, initial_gain=1.0, rngs=nnx.Rngs(0))


def test_answer_dropout_drops_whole_rows_in_training_only():
  from pnf_jax.models.pnf import PnfFusion
  fusion = PnfFusion(16, *vocab.column_masks(vocab.GROUPS), gain="none",
                     answer_dropout=0.5, rngs=nnx.Rngs(0))
  rng = np.random.default_rng(0)
  agents = jnp.asarray(rng.integers(0, 2, (4, 100, vocab.AGENT_MULTIHOT_DIM)), jnp.float32)
  full = fusion.agent_offset(agents)  # deterministic by default: evaluation sees every answer
  np.testing.assert_array_equal(fusion.agent_offset(agents, deterministic=True), full)
  masks = []
  for _ in range(2):
    dropped = fusion.agent_offset(agents, deterministic=False)
    zero = np.all(np.asarray(dropped) == 0.0, axis=-1)
    # A row is either untouched (no rescaling) or exactly an unanswered agent's zero.
    np.testing.assert_array_equal(np.asarray(dropped)[~zero], np.asarray(full)[~zero])
    assert 0.4 < zero.mean() < 0.6
    masks.append(zero)
  assert (masks[0] != masks[1]).any()  # a fresh draw each step
  scenes = jnp.ones((400, vocab.SCENE_MULTIHOT_DIM), jnp.float32)
  dropped = np.asarray(fusion.scene_offset(scenes, deterministic=False))
  assert 0.4 < np.all(dropped == 0.0, axis=-1).mean() < 0.6
  with pytest.raises(ValueError, match="answer_dropout"):
    PnfFusion(16, *vocab.column_masks(vocab.GROUPS), answer_dropout=1.0,
              rngs=nnx.Rngs(0))


def test_the_default_groups_are_the_vocabularys():
  assert sorted(presets.PNF_GROUPS) == sorted(vocab.GROUPS)


def test_embedding_init_follows_the_columns_a_row_activates():
  from pnf_jax.models.pnf import PnfFusion  # pylint: disable=g-import-not-at-top
  masks = vocab.column_masks(vocab.GROUPS)
  width = PnfFusion(256, *masks, rngs=nnx.Rngs(0))  # nnx.Linear's: variance 1/D_a
  active = PnfFusion(256, *masks, embed_fan_in=(vocab.ACTIVE_AGENT_COLUMNS,
                                                vocab.ACTIVE_SCENE_COLUMNS), rngs=nnx.Rngs(0))
  std = lambda m: float(np.std(np.asarray(m.embed.kernel[...])))  # noqa: E731
  assert std(width.agent) == pytest.approx(vocab.AGENT_MULTIHOT_DIM ** -0.5, rel=0.1)
  assert std(active.agent) == pytest.approx(vocab.ACTIVE_AGENT_COLUMNS ** -0.5, rel=0.1)
  assert std(active.scene) == pytest.approx(vocab.ACTIVE_SCENE_COLUMNS ** -0.5, rel=0.1)
  # A vehicle's answers (one column per question and its flag) give z of about unit scale.
  row = np.zeros(vocab.AGENT_MULTIHOT_DIM, np.float32)
  for q in vocab.VEHICLE.questions:
    row[vocab.agent_column("vehicle", q.name, q.choices[0])] = 1.0
  row[vocab.agent_flag_column("vehicle")] = 1.0
  z = np.asarray(active.agent.embed(jnp.asarray(row)))
  assert 0.7 < float(np.std(z)) < 1.3


def test_opening_averages_the_gate_over_answered_rows_only():
  from pnf_jax.models.pnf import PnfFusion  # pylint: disable=g-import-not-at-top
  masks = vocab.column_masks(vocab.GROUPS)
  rng = np.random.default_rng(1)
  agents = rng.integers(0, 2, (2, 6, vocab.AGENT_MULTIHOT_DIM)).astype(np.float32)
  agents[:, 4:] = 0.0  # unanswered agents: left out of the means
  scenes = np.zeros((2, vocab.SCENE_MULTIHOT_DIM), np.float32)
  plain = PnfFusion(16, *masks, gain="none", rngs=nnx.Rngs(0))
  out = plain.opening(jnp.asarray(agents), jnp.asarray(scenes))
  assert float(out["agent_gate"]) == 1.0 and int(out["agent_answered"]) == 8
  norms = np.linalg.norm(np.asarray(plain.agent_offset(jnp.asarray(agents)))[:, :4], axis=-1)
  np.testing.assert_allclose(float(out["agent_offset"]), norms.mean(), rtol=1e-5)
  assert int(out["scene_answered"]) == 0 and np.isnan(float(out["scene_gate"]))
  half = PnfFusion(16, *masks, gain="learned", initial_gain=-0.5, rngs=nnx.Rngs(0))
  np.testing.assert_allclose(float(half.opening(jnp.asarray(agents),
                                                jnp.asarray(scenes))["agent_gate"]), 0.5,
                             rtol=1e-6)  # |alpha|: the sign is the embedding's to absorb
