"""The standard attention path: jax.nn.dot_product_attention, and dropout written out beside it."""

import jax.numpy as jnp
import numpy as np
from flax import nnx

from pnf_jax.models.attention import attention


def test_dropout_is_on_only_in_training_and_keeps_the_expected_value():
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32)
             for s in ((2, 3, 2, 4), (2, 50, 2, 4), (2, 50, 2, 4)))
  mask = jnp.asarray(rng.random((2, 50)) < 0.6).at[:, 0].set(True)
  plain = attention(q, k, v, mask)
  dropout = nnx.Dropout(0.5, rngs=nnx.Rngs(dropout=0))
  np.testing.assert_array_equal(attention(q, k, v, mask, dropout, deterministic=True), plain)
  one, two = (attention(q, k, v, mask, dropout, deterministic=False) for _ in range(2))
  assert not np.allclose(one, two)  # a fresh mask each call
  # Without dropping (rate 0 through the written-out path) it is the same attention.
  none = nnx.Dropout(0.0, rngs=nnx.Rngs(dropout=0))
  none.rate = 1e-9
  np.testing.assert_allclose(attention(q, k, v, mask, none, deterministic=False), plain,
                             rtol=1e-5, atol=1e-6)
  mean = np.mean([attention(q, k, v, mask, dropout, deterministic=False) for _ in range(200)], 0)
  np.testing.assert_allclose(mean, plain, atol=0.15)  # rescaled: unbiased on average
  # Padding keys get nothing, whatever their values.
  moved = v.at[:, 1:].set(jnp.where(mask[:, 1:, None, None], v[:, 1:], 1e6))
  np.testing.assert_allclose(attention(q, k, moved, mask), plain, rtol=1e-5, atol=1e-5)
  assert jnp.all(jnp.isfinite(attention(q, k, v, jnp.zeros_like(mask))))
