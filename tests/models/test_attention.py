"""The attention kernel against jax.nn.dot_product_attention, and the dropout hash mask."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pnf_jax.models.attention import dot_product_attention, hash_keep_mask


def test_matches_the_reference_attention_with_padding():
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32)
             for s in ((2, 3, 2, 4), (2, 7, 2, 4), (2, 7, 2, 4)))
  mask = jnp.asarray(rng.random((2, 7)) < 0.6).at[:, 0].set(True)
  want = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None, None, :])
  np.testing.assert_allclose(dot_product_attention(q, k, v, mask), want, rtol=1e-5, atol=1e-6)


def test_dropout_mask_rate_independence_and_fresh_draws():
  shape = (4, 4, 64, 1000)
  a = np.asarray(hash_keep_mask(jax.random.key(0), shape, 0.1)).ravel()
  b = np.asarray(hash_keep_mask(jax.random.key(1), shape, 0.1)).ravel()
  assert abs(a.mean() - 0.9) < 2e-3
  assert abs(np.corrcoef(a, b)[0, 1]) < 5e-3  # across keys
  assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < 5e-3  # between neighbours
  assert abs(np.corrcoef(a[:-1000], a[1000:])[0, 1]) < 5e-3  # between rows
  # Through the layer: dropout is on only in training, and each call draws a new mask.
  dropout = nnx.Dropout(0.5, rngs=nnx.Rngs(dropout=0))
  q = k = v = jnp.ones((1, 2, 1, 4))
  one = dot_product_attention(q, k, v, None, dropout, deterministic=False)
  two = dot_product_attention(q, k, v, None, dropout, deterministic=False)
  assert not np.allclose(one, two)
  np.testing.assert_allclose(dot_product_attention(q, k, v, None, dropout, deterministic=True),
                             jnp.ones((1, 2, 1, 4)), rtol=1e-6)
