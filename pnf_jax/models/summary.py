"""Parameter counts of a model, per module, without allocating it (`jax.eval_shape`)."""

from __future__ import annotations

import collections

import numpy as np
from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import BatchLayout
from pnf_jax.models import presets
from pnf_jax.models.factory import create_model


def preset_layout(preset: str, multihot_dims: tuple[int, int] = (0, 0)) -> BatchLayout:
  """The BatchLayout a preset is summarised/benchmarked with (see presets.default_input_sizes);
  `multihot_dims` (D_a, D_s) for a model with PnF."""
  sizes = dict(presets.default_input_sizes(preset))
  return BatchLayout(**sizes, agent_multihot_dim=multihot_dims[0],
                     scene_multihot_dim=multihot_dims[1])


def abstract_model(model_config: config_dict.ConfigDict, layout: BatchLayout) -> nnx.Module:
  """The model with ShapeDtypeStruct parameters (nothing is initialised). PnF keeps every
  column here: which ones it masks does not change a parameter."""
  masks = (np.ones(layout.agent_multihot_dim), np.ones(layout.scene_multihot_dim))
  return nnx.eval_shape(lambda: create_model(model_config, layout, rngs=nnx.Rngs(0),
                                             pnf_column_masks=masks))


def parameter_counts(model: nnx.Module, depth: int = 2) -> dict[str, int]:
  """Parameters per module path truncated to `depth` components (e.g. 'encoder/self_layers')."""
  counts: dict[str, int] = collections.defaultdict(int)
  for path, leaf in nnx.to_flat_state(nnx.state(model, nnx.Param)):
    key = "/".join(str(p) for p in path[:depth])
    counts[key] += int(np.prod(leaf.get_value().shape))
  return dict(counts)


def total_and_pnf(model: nnx.Module) -> tuple[int, int]:
  """(total parameters, parameters of the PnF fusion)."""
  counts = parameter_counts(model, depth=1)
  return sum(counts.values()), counts.get("pnf", 0)


def format_table(model: nnx.Module, depth: int = 2) -> str:
  rows = sorted(parameter_counts(model, depth).items())
  width = max(len(k) for k, _ in rows)
  lines = [f"{'module':<{width}}  {'params':>12}", "-" * (width + 14)]
  lines += [f"{k:<{width}}  {v:>12,d}" for k, v in rows]
  total, pnf = total_and_pnf(model)
  lines.append("-" * (width + 14))
  lines.append(f"total_params={total} pnf_params={pnf}")
  return "\n".join(lines)

