"""The train state, the optimizer and the jitted train / evaluation steps.

Flax NNX is used functionally: `nnx.split(model, nnx.Param, ...)` gives a static graph
definition, the parameters and the rest of the model's variables (e.g. dropout RNG counters);
the steps below are plain functions of those pytrees, merged into a module inside the trace, and
`train.py` wraps them in `jax.jit` over the device mesh.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx

from pnf_jax.data.batch import Batch

# (prediction, batch) -> (scalar loss, dict of scalar metrics)
LossFn = Callable[[Any, Batch], tuple[jax.Array, dict[str, jax.Array]]]
# (prediction) -> (trajectories [B,T,6,F,2], scores [B,T,6]), in the target frame
AggregateFn = Callable[[Any], tuple[jax.Array, jax.Array]]

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
  """Everything that changes during training; one checkpoint item.

  Attributes:
    step: [] int32, optimizer steps done.
    params: nnx.State of the model's `nnx.Param`s (float32 master copy).
    model_state: nnx.State of the model's other variables (RNG counters, ...).
    opt_state: the optax state of `params`.
    ema_params: exponential moving average of `params` (same tree), or None when disabled.
  """
  step: jax.Array
  params: Any
  model_state: Any
  opt_state: Any
  ema_params: Any

  def eval_params(self) -> Any:
    """The parameters evaluation uses: the EMA when kept, else the live ones."""
    return self.params if self.ema_params is None else self.ema_params


def make_schedule(train_config: ml_collections.ConfigDict) -> optax.Schedule:
  """Linear warmup to `learning_rate`, then cosine decay or a step decay to `num_steps`."""
  c = train_config
  warmup = min(c.warmup_steps, c.num_steps)
  if c.lr_schedule == "cosine":
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=c.learning_rate, warmup_steps=warmup,
        decay_steps=max(c.num_steps, warmup + 1), end_value=c.learning_rate * c.lr_end_fraction)
  if c.lr_schedule == "step":
    # Boundaries are fractions of the run, so a shorter run keeps the same shape.
    boundaries = {int(f * c.num_steps): c.lr_step_factor for f in c.lr_step_boundaries}
    return optax.join_schedules(
        [optax.linear_schedule(0.0, c.learning_rate, max(warmup, 1)),
         optax.piecewise_constant_schedule(c.learning_rate,
                                           {k - warmup: v for k, v in boundaries.items()
                                            if k > warmup})],
        [warmup])
  raise ValueError(f"train.lr_schedule must be 'cosine' or 'step', got {c.lr_schedule!r}")


def make_optimizer(train_config: ml_collections.ConfigDict
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """AdamW with the schedule above, after clipping the global gradient norm (0: no clipping)."""
  schedule = make_schedule(train_config)
  adamw = optax.adamw(schedule, b1=train_config.adam_b1, b2=train_config.adam_b2,
                      weight_decay=train_config.weight_decay)
  if train_config.grad_clip_norm > 0:
    return optax.chain(optax.clip_by_global_norm(train_config.grad_clip_norm), adamw), schedule
  return adamw, schedule


def init_train_state(model: nnx.Module, tx: optax.GradientTransformation,
                     use_ema: bool) -> tuple[nnx.GraphDef, TrainState]:
  """Splits a freshly built model into its graph definition and a step-0 TrainState."""
  graphdef, params, model_state = nnx.split(model, nnx.Param, ...)
  ema = jax.tree.map(jnp.copy, params) if use_ema else None
  return graphdef, TrainState(step=jnp.zeros((), jnp.int32), params=params,
                              model_state=model_state, opt_state=tx.init(params),
                              ema_params=ema)


def _cast_floats(tree: Any, dtype: Any) -> Any:
  return jax.tree.map(
      lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _model_inputs(batch: Batch, dtype: Any) -> Batch:
  """The batch the model reads, its floats in the compute dtype but the targets': what a
  model derives its supervision from (MotionLM's tokens of the future positions) keeps
  float32, since bfloat16 rounds positions past 32 m by a quarter metre and more."""
  return dataclasses.replace(_cast_floats(batch, dtype), targets=batch.targets)


def make_train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation,
                    schedule: optax.Schedule, loss_fn: LossFn, *, ema_decay: float = 0.0,
                    compute_dtype: str = "float32"
                    ) -> Callable[[TrainState, Batch], tuple[TrainState, dict[str, jax.Array]]]:
  """Builds `train_step(state, batch) -> (state, metrics)`, to be jitted by the caller.

  With compute_dtype 'bfloat16' the float32 master parameters and the float inputs are cast
  inside the step (gradients flow back through the cast), and the prediction is cast back to
  float32 before the loss.
  """
  dtype = COMPUTE_DTYPES[compute_dtype]

  def train_step(state: TrainState, batch: Batch):
    def objective(params):
      # copy=True: dropout RNG state is updated inside value_and_grad (a fresh trace context).
      model = nnx.merge(graphdef, _cast_floats(params, dtype), state.model_state, copy=True)
      prediction = model(_model_inputs(batch, dtype), deterministic=False)
      loss, aux = loss_fn(_cast_floats(prediction, jnp.float32), batch)
      # The gates' opening is logged, not trained on (train/pnf_agent_gate, ...).
      aux = {**aux, **{f"pnf_{k}": jax.lax.stop_gradient(v)
                       for k, v in model.pnf_opening(batch).items()}}
      _, _, model_state = nnx.split(model, nnx.Param, ...)
      return loss, (aux, model_state)

    (loss, (aux, model_state)), grads = jax.value_and_grad(objective, has_aux=True)(
        state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema_params
    if ema is not None:
      ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads),
               "learning_rate": schedule(state.step), **aux}
    new_state = TrainState(step=state.step + 1, params=params, model_state=model_state,
                           opt_state=opt_state, ema_params=ema)
    return new_state, metrics

  return train_step


def make_eval_step(graphdef: nnx.GraphDef, aggregate_fn: AggregateFn, *,
                   compute_dtype: str = "float32"
                   ) -> Callable[[Any, Any, Batch], tuple[jax.Array, jax.Array]]:
  """Builds `eval_step(params, model_state, batch) -> (trajectories, scores)`: the model's
  `forecast` (Wayformer: its GMM without dropout; MotionLM: aggregated rollouts), then
  `aggregate_fn`.

  Trajectories [B,T,6,F,2] and scores [B,T,6] are the aggregated modes in the target frame.
  """
  dtype = COMPUTE_DTYPES[compute_dtype]

  def eval_step(params, model_state, batch: Batch):
    model = nnx.merge(graphdef, _cast_floats(params, dtype), model_state)
    prediction = model.forecast(_model_inputs(batch, dtype))
    trajectories, scores = aggregate_fn(_cast_floats(prediction, jnp.float32))
    return trajectories.astype(jnp.float32), scores.astype(jnp.float32)

  return eval_step


def count_params(params: Any) -> int:
  """The number of scalar parameters in a params pytree."""
  return int(sum(x.size for x in jax.tree.leaves(params)))
