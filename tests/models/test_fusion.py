"""The encoder's late and factorized fusion options (tiny preset): shapes, masks, structure."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.models import presets
from pnf_jax.models.encoder import FactorizedAgentAttention
from pnf_jax.models.summary import abstract_model, parameter_counts
from tests.models import helpers


def _config(fusion):
  config = helpers.tiny_config()
  config.encoder.fusion = fusion
  if fusion == "late":
    config.encoder.num_latents = 6  # split evenly between agents, roadgraph, traffic lights
  return config


@pytest.fixture(scope="module", params=["late", "factorized"])
def fused(request):
  return request.param, helpers.build(_config(request.param))


def test_shapes_and_padding(fused):
  _, (graphdef, state) = fused
  batch = helpers.batch(seed=4)
  batch.agents.valid[1, 0, 2] = False  # an agent with no valid step at all
  base = helpers.forward(graphdef, state, batch)
  k = presets.get_model_config("tiny").decoder.num_modes
  assert base.gmm.shape == (2, helpers.LAYOUT.num_targets, k, helpers.LAYOUT.num_future, 5)
  assert np.all(np.isfinite(base.gmm)) and np.all(np.isfinite(base.mode_logits))
  scrambled = helpers.scramble_padding(batch, np.random.default_rng(2))
  moved = helpers.forward(graphdef, state, scrambled)
  np.testing.assert_allclose(moved.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(moved.mode_logits, base.mode_logits, rtol=1e-5, atol=1e-5)


def test_late_fusion_keeps_each_modality_in_its_own_latents():
  graphdef, state = helpers.build(_config("late"))
  batch = helpers.batch(seed=5)

  @jax.jit
  def encode(state, batch):
    return nnx.merge(graphdef, state).encode(batch, deterministic=True)

  base = encode(state, batch)  # [B*T, 6, D]: agents' 2 latents, roadgraph's 2, lights' 2
  assert base.shape[:2] == (2 * helpers.LAYOUT.num_targets, 6)
  changed = batch_lib.replace_fields(batch, {"roadgraph/features": np.array(batch.roadgraph.features)})
  p, l = np.argwhere(batch.roadgraph.valid[0, 0])[0]
  changed.roadgraph.features[0, 0, p, l, :2] += 5.0
  moved = np.asarray(encode(state, changed))[0]
  np.testing.assert_allclose(moved[:2], base[0, :2], rtol=1e-6, atol=1e-6)  # agents' latents
  np.testing.assert_allclose(moved[4:], base[0, 4:], rtol=1e-6, atol=1e-6)  # lights' latents
  assert not np.allclose(moved[2:4], base[0, 2:4])  # the roadgraph's latents moved


def test_late_fusion_needs_latents_divisible_by_the_modalities():
  config = _config("late")
  config.encoder.num_latents = 7
  with pytest.raises(ValueError, match="evenly"):
    helpers.build(config)


def test_factorized_attention_reads_only_valid_tokens():
  layer = FactorizedAgentAttention(8, 2, 16, dropout=0.0, attention_dropout=0.0, remat=False,
                                   rngs=nnx.Rngs(0))
  rng = np.random.default_rng(6)
  tokens = jnp.asarray(rng.normal(size=(2, 4, 5, 8)), jnp.float32)
  valid = rng.random((2, 4, 5)) < 0.6
  valid[0, 1] = False  # an agent with no valid step
  valid[1, :, 3] = False  # a step at which no agent is valid
  out = layer(tokens, jnp.asarray(valid), deterministic=True)
  garbage = jnp.where(jnp.asarray(valid)[..., None], tokens, 1e4)
  moved = layer(garbage, jnp.asarray(valid), deterministic=True)
  assert np.all(np.isfinite(moved))
  np.testing.assert_allclose(np.asarray(moved)[valid], np.asarray(out)[valid], rtol=1e-5,
                             atol=1e-5)
  # A valid token does reach the others: through its own agent's steps, then across agents.
  t = int(np.argmax(valid[0].sum(0)))  # a step at which several agents are valid
  a = int(np.flatnonzero(valid[0, :, t])[0])
  nudged = layer(tokens.at[0, a, t, 0].add(3.0), jnp.asarray(valid), deterministic=True)
  others = valid[0].copy()
  others[a] = False
  assert not np.allclose(np.asarray(nudged)[0][others], np.asarray(out)[0][others])


def test_fusion_options_build_their_encoders():
  counts = {f: parameter_counts(abstract_model(_config(f), helpers.LAYOUT), depth=3)
            for f in ("early", "late", "factorized")}
  assert sum(k.startswith("encoder/encoders/") for k in counts["late"]) == 3
  assert "factorized/time_layer/mlp" in counts["factorized"]
  assert "factorized/space_layer/mlp" in counts["factorized"]
  assert not any(k.startswith("factorized") for k in counts["early"])
  with pytest.raises(ValueError, match="fusion"):
    helpers.build(_config("hierarchical"))
