"""Parameter counts of a model, per module, without allocating it (`jax.eval_shape`)."""

from __future__ import annotations

import collections

import numpy as np
from flax import nnx
from ml_collections import config_dict

from pnf_jax.data.batch import BatchLayout
from pnf_jax.models import presets
from pnf_jax.models.factory import create_model


def preset_layout(preset: str, model_config: config_dict.ConfigDict | None = None) -> BatchLayout:
  """The BatchLayout a preset is summarised/benchmarked with (see presets.default_input_sizes)."""
  sizes = dict(presets.default_input_sizes(preset))
  model_config = model_config or presets.get_model_config(preset)
  if model_config.pnf.enabled:
    from pnf_jax.mllm import vocab  # pylint: disable=g-import-not-at-top
    sizes.update(agent_multihot_dim=vocab.AGENT_MULTIHOT_DIM,
                 scene_multihot_dim=vocab.SCENE_MULTIHOT_DIM)
  return BatchLayout(**sizes)


def abstract_model(model_config: config_dict.ConfigDict, layout: BatchLayout) -> nnx.Module:
  """The model with ShapeDtypeStruct parameters (nothing is initialised)."""
  return nnx.eval_shape(lambda: create_model(model_config, layout, rngs=nnx.Rngs(0)))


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

