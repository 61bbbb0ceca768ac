"""The one frame transform: target frame -> global frame, for numpy, jax.numpy and TF alike."""

import jax.numpy as jnp
import numpy as np
import tensorflow as tf

from pnf_jax.data import frames


def test_to_global_rotates_then_shifts():
  xy = np.array([[[[1.0, 0.0], [0.0, 2.0]]]], np.float32)  # [B=1,T=1,2 points,2]
  origin, heading = np.array([[[10.0, 20.0]]]), np.array([[np.pi / 2]])
  out = frames.to_global(xy, origin, heading, np)
  np.testing.assert_allclose(out[0, 0], [[10.0, 21.0], [8.0, 20.0]], atol=1e-5)
  np.testing.assert_allclose(frames.to_global(jnp.asarray(xy), origin, heading, jnp), out,
                             atol=1e-5)


def test_rotate_is_the_same_arithmetic_on_every_array_type():
  rng = np.random.default_rng(0)
  x, y, angle = (rng.normal(size=5).astype(np.float32) for _ in range(3))
  want = frames.rotate(x, y, np.cos(angle), np.sin(angle))
  got = frames.rotate(tf.constant(x), tf.constant(y), tf.cos(angle), tf.sin(angle))
  for w, g in zip(want, got):
    np.testing.assert_allclose(g.numpy(), w, rtol=1e-6, atol=1e-6)
  back = frames.rotate(*want, np.cos(angle), -np.sin(angle))  # the inverse rotation
  np.testing.assert_allclose(back, (x, y), rtol=1e-5, atol=1e-5)
