"""Dense products whose backward pass XLA:CPU runs fast: `dense` and the `Dense` layer.

The gradient of a kernel, x^T g, contracts over every leading axis of the activations (E*P*L =
40,960 rows for the demo's map points). Differentiated as written, XLA:CPU copies the cotangent
into a transposed layout and runs that product outside its fast (YNNPACK) dot path: on the
2-core AMD EPYC it took 20.6 ms of the demo's 159 ms train step, one core. Written as one
[C, rows] x [rows, N] product of the flattened arrays, the same sum took 4.5 ms and the whole
step 117 ms (the model-only step, pinned to one core). The function and the parameters are
nnx.Linear's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx


def kernel_gradient(x: jax.Array, g: jax.Array) -> jax.Array:
  """The kernel's gradient of x @ kernel: x [..., C], cotangent g [..., N] -> [C, N]."""
  return x.reshape(-1, x.shape[-1]).T @ g.reshape(-1, g.shape[-1])


def dense_vjp(x: jax.Array, kernel: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The cotangents (dx, dkernel) of x @ kernel for the output cotangent g [..., N]."""
  return (g @ kernel.T).astype(x.dtype), kernel_gradient(x, g).astype(kernel.dtype)


@jax.custom_vjp
def dense(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """x [..., C] @ kernel [C, N] -> [..., N], with the backward pass above."""
  return x @ kernel


def _dense_fwd(x, kernel):
  return x @ kernel, (x, kernel)


def _dense_bwd(residuals, g):
  return dense_vjp(*residuals, g)


dense.defvjp(_dense_fwd, _dense_bwd)


class Dense(nnx.Linear):
  """nnx.Linear (same parameters, initialisers and dtype promotion) computed with `dense`."""

  def __call__(self, inputs: jax.Array) -> jax.Array:  # pylint: disable=arguments-differ
    """inputs [..., in_features] -> [..., out_features]."""
    kernel = self.kernel[...]
    bias = self.bias[...] if self.bias is not None else None
    inputs, kernel, bias = self.promote_dtype((inputs, kernel, bias), dtype=self.dtype)
    y = dense(inputs, kernel)
    if bias is not None:
      y = y + jnp.reshape(bias, (1,) * (y.ndim - 1) + (-1,))
    return y
