"""The XLA:CPU kernels against the standard ops they stand for: attention against
jax.nn.dot_product_attention, `Dense` against nnx.Linear, the folded LayerNorm projection
against the two modules, SELU against jax.nn.selu (values and gradients), and the dropout hash
mask's statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.models import cpu_kernels
from pnf_jax.models.cpu_kernels import (Dense, dense, dot_product_attention, hash_keep_mask,
                                        kernel_gradient, normalized_projection)


@pytest.mark.parametrize("per_head", [False, True])
def test_matches_the_reference_attention_with_padding(per_head):
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32)
             for s in ((3, 3, 2, 4), (3, 7, 2, 4), (3, 7, 2, 4)))
  mask = jnp.asarray(rng.random((3, 7)) < 0.6).at[:, 0].set(True)
  want = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None, None, :])
  got = dot_product_attention(q, k, v, mask, per_head=per_head)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
  # A row whose keys are all padding attends uniformly and stays finite.
  empty = mask.at[2].set(False)
  out = dot_product_attention(q, k, v, empty, per_head=per_head)
  np.testing.assert_allclose(out[2], jnp.broadcast_to(v[2].mean(0), out[2].shape), rtol=1e-5,
                             atol=1e-6)


def test_long_key_sequences_take_the_per_head_layout_with_the_same_result():
  rng = np.random.default_rng(1)
  q = jnp.asarray(rng.normal(size=(2, 3, 2, 4)), jnp.float32)
  k, v = (jnp.asarray(rng.normal(size=(2, 1100, 2, 4)), jnp.float32) for _ in range(2))
  mask = jnp.asarray(rng.random((2, 1100)) < 0.5)
  f = lambda per_head: (lambda q, k, v: dot_product_attention(q, k, v, mask,  # noqa: E731
                                                              per_head=per_head).sum())
  auto = jax.jit(f(None)).lower(q, k, v).as_text()
  assert auto == jax.jit(f(True)).lower(q, k, v).as_text() != jax.jit(f(False)).lower(
      q, k, v).as_text()
  np.testing.assert_allclose(dot_product_attention(q, k, v, mask),
                             dot_product_attention(q, k, v, mask, per_head=False),
                             rtol=1e-5, atol=1e-6)
  grads = [jax.grad(f(p), argnums=(0, 1, 2))(q, k, v) for p in (True, False)]
  for a, b in zip(*grads):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_inference_runs_query_chunks_with_the_same_values_and_gradients():
  rng = np.random.default_rng(4)
  q = jnp.asarray(rng.normal(size=(2, 128, 2, 4)), jnp.float32)  # 2 chunks of 64 queries
  k, v = (jnp.asarray(rng.normal(size=(2, 50, 2, 4)), jnp.float32) for _ in range(2))
  mask = jnp.asarray(rng.random((2, 50)) < 0.5).at[1].set(False)  # example 1: all padding
  chunked = lambda q, k, v: dot_product_attention(q, k, v, mask, per_head=True)  # noqa: E731
  plain = lambda q, k, v: dot_product_attention(q, k, v, mask, per_head=False)  # noqa: E731
  assert "while" in jax.jit(chunked).lower(q, k, v).as_text()  # the query-chunk loop is taken
  np.testing.assert_allclose(jax.jit(chunked)(q, k, v), plain(q, k, v), rtol=1e-5, atol=1e-6)
  loss = lambda f: lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v)))  # noqa: E731
  for a, b in zip(jax.grad(loss(chunked), argnums=(0, 1, 2))(q, k, v),
                  jax.grad(loss(plain), argnums=(0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_the_chunked_kernel_drops_the_same_probabilities_and_has_the_same_gradients():
  rng = np.random.default_rng(5)
  q = jnp.asarray(rng.normal(size=(2, 128, 4)), jnp.float32)
  k, v = (jnp.asarray(rng.normal(size=(2, 50, 4)), jnp.float32) for _ in range(2))
  bias = jnp.where(jnp.asarray(rng.random((2, 50)) < 0.7), 0.0, -1e9)[:, None, :]
  key = jax.random.key(7)
  seed = jax.random.bits(key, (), jnp.uint32)
  chunked = lambda q, k, v: cpu_kernels._chunked_head(q, k, v, bias, seed, 0.3)  # noqa: E731
  one_pass = lambda q, k, v: cpu_kernels._head(q, k, v, bias, key, 0.3)  # noqa: E731
  np.testing.assert_allclose(jax.jit(chunked)(q, k, v), one_pass(q, k, v), rtol=1e-5, atol=1e-6)
  loss = lambda f: lambda q, k, v: jnp.sum(jnp.sin(3 * f(q, k, v)))  # noqa: E731
  for a, b in zip(jax.jit(jax.grad(loss(chunked), argnums=(0, 1, 2)))(q, k, v),
                  jax.grad(loss(one_pass), argnums=(0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_normalized_projection_is_the_layer_norm_then_the_linear_layer():
  rngs = nnx.Rngs(0)
  norm, proj = nnx.LayerNorm(8, rngs=rngs), nnx.Linear(8, 6, rngs=rngs)
  rng = np.random.default_rng(2)
  norm.scale[...] = jnp.asarray(rng.normal(size=8), jnp.float32)
  norm.bias[...] = jnp.asarray(rng.normal(size=8), jnp.float32)
  proj.bias[...] = jnp.asarray(rng.normal(size=6), jnp.float32)
  x = jnp.asarray(rng.normal(size=(3, 5, 8)) * 3 + 1, jnp.float32)
  np.testing.assert_allclose(normalized_projection(norm, proj, x), proj(norm(x)), rtol=1e-5,
                             atol=1e-5)
  # The gradients reach the norm's parameters as they would through the two modules.
  def loss(fn):
    def f(state):
      n, p = nnx.merge(graphdef, state)
      return jnp.sum(jnp.sin(fn(n, p, x)))
    return jax.grad(f)(state)
  graphdef, state = nnx.split((norm, proj))
  fused = loss(normalized_projection)
  plain = loss(lambda n, p, x: p(n(x)))
  for a, b in zip(jax.tree.leaves(fused), jax.tree.leaves(plain)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_normalized_projection_in_column_blocks_has_the_same_values_and_gradients():
  rngs = nnx.Rngs(1)
  norm, proj = nnx.LayerNorm(8, rngs=rngs), nnx.Linear(8, 12, rngs=rngs)
  rng = np.random.default_rng(3)
  norm.bias[...] = jnp.asarray(rng.normal(size=8), jnp.float32)
  x = jnp.asarray(rng.normal(size=(2, 5, 8)), jnp.float32)
  weights = jnp.asarray(rng.normal(size=(2, 5, 12)), jnp.float32)
  graphdef, state = nnx.split((norm, proj))

  def loss(blocks):
    def f(state, x):
      n, p = nnx.merge(graphdef, state)
      out = normalized_projection(n, p, x, num_blocks=blocks)
      out = jnp.concatenate(out, axis=-1) if blocks > 1 else out
      return jnp.sum(jnp.sin(out) * weights)
    return f

  np.testing.assert_allclose(loss(4)(state, x), loss(1)(state, x), rtol=1e-6)
  blocks = normalized_projection(norm, proj, x, num_blocks=4)
  assert len(blocks) == 4 and all(b.shape == (2, 5, 3) for b in blocks)
  for a, b in zip(jax.tree.leaves(jax.grad(loss(4), argnums=(0, 1))(state, x)),
                  jax.tree.leaves(jax.grad(loss(1), argnums=(0, 1))(state, x))):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_dropout_mask_rate_independence_and_fresh_draws():
  shape = (4, 4, 64, 1000)
  a = np.asarray(hash_keep_mask(jax.random.key(0), shape, 0.1)).ravel()
  b = np.asarray(hash_keep_mask(jax.random.key(1), shape, 0.1)).ravel()
  assert abs(a.mean() - 0.9) < 2e-3
  assert abs(np.corrcoef(a, b)[0, 1]) < 5e-3  # across keys
  assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < 5e-3  # between neighbours
  assert abs(np.corrcoef(a[:-1000], a[1000:])[0, 1]) < 5e-3  # between rows


@pytest.mark.parametrize("per_head", [False, True])
def test_dropout_is_on_only_in_training_and_draws_a_new_mask_per_call_and_head(per_head):
  dropout = nnx.Dropout(0.5, rngs=nnx.Rngs(dropout=0))
  q = k = v = jnp.ones((1, 2, 2, 4))
  one = dot_product_attention(q, k, v, None, dropout, deterministic=False, per_head=per_head)
  two = dot_product_attention(q, k, v, None, dropout, deterministic=False, per_head=per_head)
  assert not np.allclose(one, two)
  np.testing.assert_allclose(
      dot_product_attention(q, k, v, None, dropout, deterministic=True, per_head=per_head),
      jnp.ones((1, 2, 2, 4)), rtol=1e-6)
  # Each head gets its own mask (a shared one would give identical heads here).
  many = [dot_product_attention(q, k, v, None, dropout, deterministic=False, per_head=per_head)
          for _ in range(8)]
  assert any(not np.allclose(m[:, :, 0], m[:, :, 1]) for m in many)


@pytest.mark.parametrize("shape", [(5,), (7, 5), (3, 4, 2, 5)])
@pytest.mark.parametrize("use_bias", [True, False])
def test_dense_matches_nnx_linear_in_parameters_values_and_gradients(shape, use_bias):
  ours = Dense(5, 6, use_bias=use_bias, rngs=nnx.Rngs(3))
  ref = nnx.Linear(5, 6, use_bias=use_bias, rngs=nnx.Rngs(3))
  if use_bias:  # a non-zero bias, so that its gradient and its broadcast are checked
    ours.bias[...] = ref.bias[...] = jnp.arange(6, dtype=jnp.float32) / 7
  ours_def, ours_state = nnx.split(ours)
  ref_def, ref_state = nnx.split(ref)
  # The same parameter tree, so checkpoints written before `Dense` restore into it.
  assert jax.tree.structure(ours_state) == jax.tree.structure(ref_state)
  for a, b in zip(jax.tree.leaves(ours_state), jax.tree.leaves(ref_state)):
    np.testing.assert_array_equal(a, b)

  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  w = jnp.asarray(rng.normal(size=shape[:-1] + (6,)), jnp.float32)

  def loss(graphdef):
    def f(state, x):
      return jnp.sum(jnp.sin(nnx.merge(graphdef, state)(x)) * w)
    return jax.jit(jax.value_and_grad(f, argnums=(0, 1)))

  (ours_loss, (ours_dstate, ours_dx)) = loss(ours_def)(ours_state, x)
  (ref_loss, (ref_dstate, ref_dx)) = loss(ref_def)(ref_state, x)
  np.testing.assert_allclose(ours_loss, ref_loss, rtol=1e-6)
  np.testing.assert_allclose(ours_dx, ref_dx, rtol=1e-5, atol=1e-6)
  for a, b in zip(jax.tree.leaves(ours_dstate), jax.tree.leaves(ref_dstate)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_bfloat16_inputs_give_bfloat16_outputs_and_gradients():
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=(4, 3, 8)), jnp.bfloat16)
  kernel = jnp.asarray(rng.normal(size=(8, 2)), jnp.bfloat16)
  y = dense(x, kernel)
  assert y.dtype == jnp.bfloat16
  dx, dkernel = jax.grad(lambda x, k: jnp.sum(dense(x, k).astype(jnp.float32)),
                         argnums=(0, 1))(x, kernel)
  assert dx.dtype == dkernel.dtype == jnp.bfloat16
  want = np.broadcast_to(np.asarray(x, np.float32).sum((0, 1))[:, None], (8, 2))
  np.testing.assert_allclose(np.asarray(dkernel, np.float32), want, rtol=2e-2, atol=2e-2)


def test_kernel_gradient_sums_over_every_leading_axis():
  rng = np.random.default_rng(2)
  x, g = rng.normal(size=(2, 3, 4, 5)), rng.normal(size=(2, 3, 4, 6))
  np.testing.assert_allclose(kernel_gradient(jnp.asarray(x), jnp.asarray(g)),
                             np.einsum("abci,abcj->ij", x, g), rtol=1e-5, atol=1e-5)


def test_selu_through_exp_is_jax_nn_selu_in_value_and_gradient():
  cpu_selu = lambda x: cpu_kernels.selu(x, True)  # noqa: E731
  x = np.concatenate([np.linspace(-30, 30, 601), [-1e-6, 0.0, 1e-6]]).astype(np.float32)
  np.testing.assert_allclose(cpu_selu(x), jax.nn.selu(x), rtol=1e-6, atol=4e-7)
  grad = lambda f: jax.vmap(jax.grad(f))(x)  # noqa: E731
  np.testing.assert_allclose(grad(cpu_selu), grad(jax.nn.selu), rtol=1e-6, atol=4e-7)
  half = cpu_selu(x.astype(jax.numpy.bfloat16))
  assert half.dtype == jax.numpy.bfloat16
  np.testing.assert_allclose(np.asarray(half, np.float32), jax.nn.selu(x), rtol=2e-2, atol=2e-2)


@pytest.mark.parametrize("on", [True, False])
def test_keep_masks_keep_the_asked_fraction_with_fresh_draws(on):
  a = np.asarray(cpu_kernels.keep_mask(jax.random.key(0), (200, 500), 0.3, on))
  b = np.asarray(cpu_kernels.keep_mask(jax.random.key(1), (200, 500), 0.3, on))
  assert a.dtype == np.bool_ and abs(a.mean() - 0.7) < 5e-3 and (a != b).any()


def test_the_switch_is_on_exactly_with_the_cpu_backend():
  assert cpu_kernels.enabled("on") and not cpu_kernels.enabled("off")
  assert cpu_kernels.enabled("auto") == (jax.default_backend() == "cpu")
  with pytest.raises(ValueError, match="cpu_kernels"):
    cpu_kernels.enabled("fast")
