"""Shared set-up for the model tests: the tiny preset on a tiny layout, called functionally."""

from __future__ import annotations

import functools

import jax
import numpy as np
from flax import nnx

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import womd_spec
from pnf_jax.data.batch import Batch, BatchLayout, random_batch
from pnf_jax.mllm import vocab
from pnf_jax.models import factory, presets

LAYOUT = BatchLayout(num_targets=2, num_agents=4, num_history=3, num_future=6, num_polylines=3,
                     points_per_polyline=4, num_traffic_lights=2,
                     agent_multihot_dim=vocab.AGENT_MULTIHOT_DIM,
                     scene_multihot_dim=vocab.SCENE_MULTIHOT_DIM)


def tiny_config(**pnf):
  config = presets.get_model_config("tiny")
  config.pnf.update(pnf)
  return config


def create_model(config, layout: BatchLayout = LAYOUT, **kw):
  """factory.create_model with the PnF column masks of the config's groups."""
  return factory.create_model(config, layout, pnf_column_masks=vocab.column_masks(
      config.pnf.groups), **kw)


def build(config, layout: BatchLayout = LAYOUT, seed: int = 0):
  return nnx.split(create_model(config, layout, rngs=nnx.Rngs(seed)))


@functools.partial(jax.jit, static_argnums=0)
def forward(graphdef, state, batch: Batch):
  return nnx.merge(graphdef, state)(batch, deterministic=True)


def batch(seed: int = 0, layout: BatchLayout = LAYOUT, batch_size: int = 2) -> Batch:
  b = random_batch(layout, batch_size, seed=seed, valid_fraction=0.7)
  rng = np.random.default_rng(seed)
  # Sparse multi-hots like real answers (random_batch fills floats with normals).
  b.mllm.agent_multihot = (rng.random(b.mllm.agent_multihot.shape) < 0.2).astype(np.float32)
  b.mllm.scene_multihot = (rng.random(b.mllm.scene_multihot.shape) < 0.2).astype(np.float32)
  return b


def scramble_padding(batch, rng):
  """Writes garbage (huge values and NaN) into every padded agent step, point and light."""
  fields = {k: np.array(v) for k, v in batch_lib.flatten(batch).items()}
  for feat, valid in (("agents/features", "agents/valid"), ("roadgraph/features", "roadgraph/valid"),
                      ("traffic_lights/features", "traffic_lights/valid")):
    x = fields[feat]
    pad = ~fields[valid]
    garbage = rng.normal(size=x.shape).astype(np.float32) * 1e4
    garbage.flat[::7] = np.nan
    x[pad] = garbage[pad]
  agent_padding = ~fields["agents/valid"].any(-1)  # agents with no valid step
  for ids, pad, depth in (
      ("roadgraph/type", ~fields["roadgraph/valid"], womd_spec.NUM_ROADGRAPH_TYPES),
      ("traffic_lights/state", ~fields["traffic_lights/valid"],
       womd_spec.NUM_TRAFFIC_LIGHT_STATES),
      ("agents/type", agent_padding, womd_spec.NUM_AGENT_TYPES)):
    x = fields[ids]  # any id where there is nothing, -1 included
    x[pad] = rng.integers(-1, depth, size=x.shape, dtype=np.int8)[pad]
  return batch_lib.unflatten(fields)


def with_weights_of(model, state):
  """(graphdef, state) of `model` (a split model) with every variable it shares with `state`
  copied from there: a baseline with a +PnF model's weights."""
  graphdef, own = model
  source = dict(nnx.to_flat_state(state))
  return graphdef, nnx.from_flat_state([(path, source[path])
                                        for path, _ in nnx.to_flat_state(own)])


def opened_gates(state):
  """The state with every PnF gate parameter moved off its closed initial value (as training
  would), so that answers reach the forecast."""
  def open_gate(path, x):
    names = [str(getattr(p, "key", getattr(p, "name", p))) for p in path]
    if "pnf" in names and "gain" in names:
      return x + 0.5
    return x
  return jax.tree_util.tree_map_with_path(open_gate, state)
