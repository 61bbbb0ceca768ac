"""What a forecasting model returns."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Prediction:
  """A Gaussian mixture over each target's future, in the target frame.

  Shapes: B scenarios, T targets, K modes, F future steps.

  Attributes:
    gmm: [B,T,K,F,5] float32 per step: mean x, mean y, log sigma x, log sigma y (unclipped;
      the loss and aggregation clip them), correlation rho in (-1, 1).
    mode_logits: [B,T,K] float32, unnormalised log-probabilities of the modes.
    intention_points: [B,T,K,2] float32, the point each mode is anchored on (metres, target
      frame, last future step), or None for a decoder without intention points
      (`pnf_jax.models.intention_points`).
  """
  gmm: Any
  mode_logits: Any
  intention_points: Any = None

  @property
  def means(self) -> jax.Array:
    """[B,T,K,F,2] mode trajectories (the GMM means)."""
    return self.gmm[..., :2]


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TokenLogits:
  """MotionLM's teacher-forced output: next-token logits against the ground-truth tokens.

  Shapes: B scenarios, T targets, N modelled agents, S token steps, V actions
  (`pnf_jax.models.motion_tokens`).

  Attributes:
    logits: [B,T,N,S,V] float32, unnormalised log-probabilities of each step's action.
    tokens: [B,T,N,S] int32, the ground-truth actions (greedy tokenisation).
    valid: [B,T,N,S] bool, steps whose true position is known (the loss counts these).
  """
  logits: Any
  tokens: Any
  valid: Any
