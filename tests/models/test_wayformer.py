"""Shapes, masks, config depth and gradients of the Wayformer model (tiny preset)."""


import jax
import numpy as np
import pytest
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.mllm import vocab
from pnf_jax.models import cpu_kernels, presets
from pnf_jax.models.loss import compute_loss
from pnf_jax.models.summary import abstract_model, parameter_counts, preset_layout
from tests.models import helpers


@pytest.fixture(scope="module")
def tiny():
  return helpers.build(helpers.tiny_config())


def test_output_shapes_and_range(tiny):
  graphdef, state = tiny
  pred = helpers.forward(graphdef, state, helpers.batch())
  lay = helpers.LAYOUT
  k = presets.get_model_config("tiny").decoder.num_modes
  assert pred.gmm.shape == (2, lay.num_targets, k, lay.num_future, 5)
  assert pred.mode_logits.shape == (2, lay.num_targets, k)
  assert np.all(np.isfinite(pred.gmm)) and np.all(np.abs(pred.gmm[..., 4]) < 1)


def test_padded_values_do_not_move_the_output(tiny):
  graphdef, state = tiny
  batch = helpers.batch(seed=1)
  batch.agents.valid[1, 1] = False  # a target with no context at all ...
  batch.roadgraph.valid[1, 1] = False  # ... and no roadgraph
  batch.traffic_lights.valid[1, 1] = False
  batch.agents.valid[1, 1, 0, -1] = True  # (it still has its current step)
  base = helpers.forward(graphdef, state, batch)
  scrambled = helpers.scramble_padding(batch, np.random.default_rng(0))
  moved = helpers.forward(graphdef, state, scrambled)
  np.testing.assert_allclose(moved.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(moved.mode_logits, base.mode_logits, rtol=1e-5, atol=1e-5)
  # The masks are what hides them: changing a valid point does move the output.
  changed = batch_lib.replace_fields(batch, {"roadgraph/features": np.array(batch.roadgraph.features)})
  p, l = np.argwhere(batch.roadgraph.valid[0, 0])[0]
  changed.roadgraph.features[0, 0, p, l, :2] += 5.0
  assert not np.allclose(helpers.forward(graphdef, state, changed).gmm[0, 0], base.gmm[0, 0])


def test_the_per_head_attention_layout_gives_the_same_model_and_hides_padding(tiny, monkeypatch):
  """Long key sequences (the real encoder's 12,213 tokens) take the per-head layout; force it."""
  graphdef, state = tiny
  batch = helpers.batch(seed=3)
  batch.roadgraph.valid[0, 1] = False
  base = helpers.forward(graphdef, state, batch)
  monkeypatch.setattr(cpu_kernels, "PER_HEAD_MIN_KEYS", 1)
  forward = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b, deterministic=True))
  per_head = forward(state, batch)
  np.testing.assert_allclose(per_head.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  moved = forward(state, helpers.scramble_padding(batch, np.random.default_rng(1)))
  np.testing.assert_allclose(moved.gmm, base.gmm, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(moved.mode_logits, base.mode_logits, rtol=1e-5, atol=1e-5)
  # ... and the same gradients (its K/V projection has its own backward).
  config = presets.get_model_config("tiny")
  def grads():
    graph, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)
    def loss(p):
      pred = nnx.merge(graph, p, rest)(batch, deterministic=True)
      return compute_loss(pred, batch, config.loss)[0]
    return jax.tree.leaves(jax.jit(jax.grad(loss))(params))
  per_head_grads = grads()
  monkeypatch.setattr(cpu_kernels, "PER_HEAD_MIN_KEYS", 10**9)
  head_major_grads = grads()
  # Absolute tolerance on the gradients' scale: some (the key bias) are zero up to rounding.
  scale = max(float(np.abs(g).max()) for g in head_major_grads)
  for a, b in zip(per_head_grads, head_major_grads):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * scale)


def test_every_configured_depth_is_built():
  config = presets.get_model_config("tiny")
  config.encoder.num_self_attention_layers = 3
  config.encoder.num_cross_attention_layers = 2
  config.decoder.num_layers = 2
  counts = parameter_counts(abstract_model(config, helpers.LAYOUT), depth=3)
  layers = {k.rsplit("/", 1)[0]: 0 for k in counts}
  for k in counts:
    layers[k.rsplit("/", 1)[0]] += 1
  assert layers["encoder/self_layers"] == 3 and layers["encoder/cross_layers"] == 2
  assert layers["decoder/self_layers"] == 2 and layers["decoder/cross_layers"] == 2


def test_preset_sizes():
  for preset, low, high in (("paper", 7.2e6, 7.45e6), ("unitraj_parity", 15.0e6, 15.4e6)):
    config = presets.get_model_config(preset)
    config.pnf.enabled = False
    total = sum(parameter_counts(abstract_model(config, preset_layout(preset, vocab.multihot_dims(config.pnf.enabled)))).values())
    assert low < total < high, (preset, total)


def test_gradients_are_finite_and_reach_every_parameter(tiny):
  graphdef, state = tiny
  graphdef, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)
  # The PnF gates start closed (alpha = 0), which by design stops the gradient to the answer
  # embeddings at initialisation; open them as training does, then every path must carry one.
  params = jax.tree_util.tree_map_with_path(
      lambda path, x: x + 0.5 if {"pnf", "gain"} <= {str(getattr(p, "key", p)) for p in path}
      else x, params)
  config = presets.get_model_config("tiny")
  batch = helpers.batch(seed=2)

  @jax.jit
  def grad_fn(params):
    def loss_fn(p):
      pred = nnx.merge(graphdef, p, rest)(batch, deterministic=True)
      return compute_loss(pred, batch, config.loss)[0]
    return jax.grad(loss_fn)(params)

  grads = grad_fn(params)
  leaves = [np.asarray(g) for g in jax.tree.leaves(grads)]
  assert all(np.all(np.isfinite(g)) for g in leaves)
  # Zero-initialised embeddings and all weights receive a signal (the mask does not cut paths).
  assert sum(bool(np.any(g != 0)) for g in leaves) == len(leaves)


def test_training_mode_dropout_and_remat_under_a_functional_step():
  """Dropout inside jax.value_and_grad needs nnx.merge(..., copy=True); remat keeps the grads."""
  results = []
  for remat in (False, True):
    config = presets.get_model_config("tiny")
    config.update(remat=remat, dropout=0.1, attention_dropout=0.1)
    graphdef, params, rest = nnx.split(nnx.merge(*helpers.build(config)), nnx.Param, ...)
    batch = helpers.batch(seed=6)

    def objective(p, r):
      model = nnx.merge(graphdef, p, r, copy=True)
      loss = compute_loss(model(batch, deterministic=False), batch, config.loss)[0]
      return loss, nnx.state(model, nnx.Not(nnx.Param))

    step = jax.jit(jax.value_and_grad(objective, has_aux=True))
    (loss, rest2), grads = step(params, rest)
    (loss2, _), _ = step(params, rest2)
    assert np.isfinite(loss) and loss != loss2  # the RNG counters advanced: new masks
    results.append([np.asarray(g) for g in jax.tree.leaves(grads)])
  for a, b in zip(*results):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("fusion", ["early", "factorized"])
def test_cpu_kernels_and_standard_ops_are_one_model(fusion):
  """model.cpu_kernels switches kernels, not the model: the same parameters, forecasts and
  gradients with the XLA:CPU kernels and with the standard ops."""
  models = {}
  for setting in ("on", "off"):
    config = helpers.tiny_config(enabled=True)
    config.cpu_kernels, config.encoder.fusion = setting, fusion
    config.pnf.gain = "learned"
    models[setting] = (config, *helpers.build(config))
  (config, graph_on, state_on), (_, graph_off, state_off) = models["on"], models["off"]
  assert jax.tree.structure(state_on) == jax.tree.structure(state_off)
  for a, b in zip(jax.tree.leaves(state_on), jax.tree.leaves(state_off)):
    if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):  # the dropout streams' keys
      a, b = jax.random.key_data(a), jax.random.key_data(b)
    np.testing.assert_array_equal(a, b)
  batch = helpers.batch(seed=2)
  on, off = helpers.forward(graph_on, state_on, batch), helpers.forward(graph_off, state_off, batch)
  np.testing.assert_allclose(on.gmm, off.gmm, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(on.mode_logits, off.mode_logits, rtol=1e-4, atol=1e-4)

  def grads(graphdef, state):
    graph, params, rest = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)
    def loss(p):
      pred = nnx.merge(graph, p, rest)(batch, deterministic=True)
      return compute_loss(pred, batch, config.loss)[0]
    return jax.tree.leaves(jax.jit(jax.grad(loss))(params))

  with_kernels, standard = grads(graph_on, state_on), grads(graph_off, state_off)
  scale = max(float(np.abs(g).max()) for g in standard)
  for a, b in zip(with_kernels, standard):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * scale)
