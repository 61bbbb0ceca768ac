"""`Dense` is nnx.Linear with a hand-written backward pass: same parameters, values, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pnf_jax.models.dense import Dense, dense, kernel_gradient


@pytest.mark.parametrize("shape", [(5,), (7, 5), (3, 4, 2, 5)])
@pytest.mark.parametrize("use_bias", [True, False])
def test_matches_nnx_linear_in_parameters_values_and_gradients(shape, use_bias):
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
