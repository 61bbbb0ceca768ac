"""MotionLM's motion tokens: Verlet-wrapped position deltas on a uniform acceleration grid.

A token step is `stride` record steps (0.5 s: 5 WOMD steps, 1 nuScenes step), S of them over
the future. With p_k the position after token step k and v_k = p_k - p_{k-1} the displacement
of that step, an action a_k chooses the change of displacement:
    v_k = v_{k-1} + a_k,   p_k = p_{k-1} + v_k,   a_k in {-m, .., m}^2 (num_bins per axis),
starting from p_0 = the agent's current position and v_0 = its current velocity times the
token interval. Constant velocity is the centre action, so the 13 x 13 grid spends its
resolution on changes of motion, not on speed. The grid is separable, so the action nearest a
point is the nearest bin on each axis.

Ground truth is tokenised greedily along the trajectory: each step takes the action whose
position lies nearest the true one, from the positions the earlier actions reached, so the
error never accumulates (it stays within half a bin per axis while the true motion's change
fits the grid). A step without a valid true position takes the centre action; the loss skips
it. `detokenize` inverts `tokenize` exactly on the grid; `upsample` interpolates the token
positions back to the record's steps (exact at each token step).

Shapes: [...] any leading dims, F record future steps, S = F / stride token steps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class MotionTokenizer:
  """The action grid and the record/token step relation.

  Attributes:
    num_bins: bins per axis (odd, so that constant velocity is an action).
    max_delta_m: the largest change of displacement per token step on each axis (metres): the
      grid spans [-max_delta_m, max_delta_m].
    stride: record steps per token step.
    num_steps: S, token steps over the future.
    interval_s: seconds per token step (turns a velocity into a displacement per step).
  """
  num_bins: int
  max_delta_m: float
  stride: int
  num_steps: int
  interval_s: float

  def __post_init__(self):
    if self.num_bins < 3 or self.num_bins % 2 == 0:
      raise ValueError(f"motionlm.num_bins={self.num_bins}: must be odd and >= 3 (constant "
                       "velocity is the centre bin)")
    if self.max_delta_m <= 0:
      raise ValueError(f"motionlm.max_delta_m={self.max_delta_m}: must be > 0")

  @classmethod
  def for_layout(cls, num_bins: int, max_delta_m: float, token_interval_s: float,
                 step_seconds: float, num_future: int) -> "MotionTokenizer":
    """The tokenizer of records with `step_seconds` steps and `num_future` future steps."""
    stride = int(round(token_interval_s / step_seconds))
    if stride < 1 or abs(stride * step_seconds - token_interval_s) > 1e-6:
      raise ValueError(f"motionlm.token_interval_s={token_interval_s}: must be a whole number "
                       f"of the records' {step_seconds} s steps")
    if num_future % stride:
      raise ValueError(f"the records' {num_future} future steps are not a whole number of "
                       f"{stride}-step tokens (motionlm.token_interval_s={token_interval_s})")
    return cls(num_bins, float(max_delta_m), stride, num_future // stride,
               float(stride * step_seconds))

  @property
  def num_actions(self) -> int:
    return self.num_bins ** 2

  @property
  def start_token(self) -> int:
    """The decoder's first input (never an output)."""
    return self.num_actions

  @property
  def bin_m(self) -> float:
    return 2.0 * self.max_delta_m / (self.num_bins - 1)

  @property
  def centre_action(self) -> int:
    c = self.num_bins // 2
    return c * self.num_bins + c

  def action_deltas(self) -> np.ndarray:
    """[num_actions, 2] float32: action a = ix * num_bins + iy changes the displacement by
    (values[ix], values[iy])."""
    values = np.linspace(-self.max_delta_m, self.max_delta_m, self.num_bins)
    ix, iy = np.divmod(np.arange(self.num_actions), self.num_bins)
    return np.stack([values[ix], values[iy]], axis=-1).astype(np.float32)

  def token_step_indices(self) -> np.ndarray:
    """[S] the record future step each token step ends on."""
    return np.arange(1, self.num_steps + 1) * self.stride - 1

  def tokenize(self, future_xy: jax.Array, future_valid: jax.Array, start_xy: jax.Array,
               start_velocity: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Greedy tokens of a trajectory: future_xy [...,F,2], future_valid [...,F], start_xy
    [...,2], start_velocity [...,2] (m/s) -> (tokens [...,S] int32, valid [...,S] bool)."""
    steps = self.token_step_indices()
    goal = jnp.moveaxis(future_xy[..., steps, :].astype(jnp.float32), -2, 0)  # [S,...,2]
    valid = future_valid[..., steps]
    valid_s = jnp.moveaxis(valid, -1, 0)  # [S,...]
    half = self.num_bins // 2

    def step(carry, inputs):
      p, v = carry
      g, ok = inputs
      index = jnp.clip(jnp.round((g - (p + v)) / self.bin_m), -half, half)
      index = jnp.where(ok[..., None], index, 0.0)
      v = v + index * self.bin_m
      p = p + v
      bins = (index + half).astype(jnp.int32)
      return (p, v), bins[..., 0] * self.num_bins + bins[..., 1]

    v0 = start_velocity.astype(jnp.float32) * self.interval_s
    _, tokens = jax.lax.scan(step, (start_xy.astype(jnp.float32), v0), (goal, valid_s))
    return jnp.moveaxis(tokens, 0, -1), valid

  def detokenize(self, tokens: jax.Array, start_xy: jax.Array,
                 start_velocity: jax.Array) -> jax.Array:
    """tokens [...,S] (actions) -> positions [...,S,2] after each token step."""
    deltas = jnp.asarray(self.action_deltas())[jnp.clip(tokens, 0, self.num_actions - 1)]
    v0 = start_velocity.astype(jnp.float32) * self.interval_s
    v = v0[..., None, :] + jnp.cumsum(deltas, axis=-2)
    return start_xy.astype(jnp.float32)[..., None, :] + jnp.cumsum(v, axis=-2)

  def upsample(self, token_xy: jax.Array, start_xy: jax.Array) -> jax.Array:
    """token_xy [...,S,2] -> [...,F,2] at every record step: linear between token steps (and
    from start_xy at the current step), equal to token_xy at each token step."""
    start = jnp.broadcast_to(start_xy[..., None, :], token_xy.shape[:-2] + (1, 2))
    points = jnp.concatenate([start.astype(token_xy.dtype), token_xy], -2)
    u = np.arange(1, self.num_steps * self.stride + 1) / self.stride  # [F] in token steps
    lo = np.floor(u).astype(np.int32)
    hi = np.minimum(lo + 1, self.num_steps)
    frac = jnp.asarray((u - lo)[:, None], token_xy.dtype)
    return points[..., lo, :] * (1.0 - frac) + points[..., hi, :] * frac
