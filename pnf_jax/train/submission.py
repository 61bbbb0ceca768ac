"""The WOMD challenge submission from `--mode=predict` files: build, validate against the
split's records, write (`tools/export_submission.py` is its command line; the message types
and the validator are `pnf_jax.eval.womd_submission`)."""

from __future__ import annotations

import os

import numpy as np

from pnf_jax.data import files as files_lib
from pnf_jax.data import records
from pnf_jax.eval import womd_submission
from pnf_jax.train import predict


def header_of(metadata: dict, *, public_model_names=(), num_model_parameters: str = "",
              **fields) -> womd_submission.Header:
  """The header of predictions with `metadata`: the parameter count from the file unless
  given; a model that read MLLM answers (PnF) must name the MLLM."""
  pnf = bool(metadata.get("model", {}).get("pnf", {}).get("enabled"))
  if pnf and not public_model_names:
    raise ValueError("the predictions' model read MLLM answers (PnF): name the MLLM with "
                     "--public_model_names (e.g. gemini-1.5-flash)")
  params = num_model_parameters
  if not params:
    if "num_params" not in metadata:
      raise ValueError("the predictions file has no parameter count: pass "
                       "--num_model_parameters (e.g. 7.3M)")
    params = womd_submission.parameter_count_text(int(metadata["num_params"]))
  return womd_submission.Header(
      num_model_parameters=params, public_model_names=list(public_model_names),
      uses_public_model_pretraining=bool(public_model_names), **fields)


def export(predictions: str, out: str, make_header, split_files: str = "",
           num_shards: int = 8) -> str:
  """Builds, validates and writes the submission of the predictions files `predictions`
  (path, glob or comma list) to `out`; `make_header(metadata)` gives its header. Returns the
  line to print. Nothing is written unless the submission validates."""
  parts = [predict.read_predictions(p) for p in files_lib.list_shards(predictions)]
  steps = {p.metadata.get("checkpoint_step") for p in parts}
  if len(steps) > 1:
    raise ValueError(f"the predictions files come from several checkpoints {sorted(steps)}")
  rows = {name: np.concatenate([getattr(p, name) for p in parts])
          for name in ("scenario_id", "object_id", "trajectory", "score")}
  split = split_files or parts[0].metadata.get("eval_files", "")
  if not split:
    raise ValueError("give --split_files (the predictions name no eval files)")
  submission = womd_submission.build(rows["scenario_id"], rows["object_id"],
                                     rows["trajectory"], rows["score"],
                                     make_header(parts[0].metadata))
  womd_submission.validate(submission, records.objects_to_predict(files_lib.list_shards(split)))
  tmp = out + ".tmp"
  names = womd_submission.write_archive(submission, tmp, num_shards)
  os.replace(tmp, out)
  return (f"{out}: {len(submission.scenario_predictions)} scenarios, "
          f"{len(rows['object_id'])} objects, {len(names)} protos (validated against {split})")


def check(archive: str, split_files: str) -> str:
  """Validates the tar.gz `archive` against the split's records; returns the line to print."""
  submission = womd_submission.read_archive(archive)
  womd_submission.validate(submission,
                           records.objects_to_predict(files_lib.list_shards(split_files)))
  return f"{archive}: valid, {len(submission.scenario_predictions)} scenarios"
