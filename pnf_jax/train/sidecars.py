"""MLLM sidecars made by the run itself: the demo's simulated answers on its synthetic splits,
and on nuScenes the simulated answers from the annotators' labels when PnF has no sidecars.

`ensure_sidecars` annotates once and marks the folder `COMPLETE` with what the answers were
made from; later calls with the same shards and settings return at once.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from typing import Sequence

import ml_collections

from pnf_jax.mllm import parse, prompts, vocab

def _mllm_setting(config: ml_collections.ConfigDict) -> str:
  c = config.mllm
  return json.dumps({"model": c.model, "mode": c.mode, "simulated": c.simulated.to_dict(),
                     "agent_classes": c.agent_classes, "images": c.images, "bev": c.bev.to_dict()},
                    sort_keys=True, default=str)


def sidecar_dir(config: ml_collections.ConfigDict, train_glob: str) -> str:
  """Where `ensure_sidecars` keeps the answers of `config.mllm` for the dataset of train_glob.

  train_glob: a path, glob or comma list of the training shards; the folder is beside them.
  One folder per MLLM setting (the annotate job refuses to mix settings in one folder), so
  demo ablations over the simulated backend's accuracy or rates each get their own answers.
  """
  c = config.mllm
  digest = hashlib.sha256(_mllm_setting(config).encode()).hexdigest()[:8]
  return os.path.join(os.path.dirname(train_glob.split(",")[0]),
                      f"mllm_{c.backend}_k{int(c.time_offset_s)}_{digest}")


def ensure_sidecars(config: ml_collections.ConfigDict, globs: Sequence[str]) -> str:
  """Annotates every shard with `config.mllm` (simulated by default); returns the sidecar dir.

  A finished annotation is marked `COMPLETE` with what it was made from (the shards' names,
  sizes and modification times, the MLLM settings, the parser, prompt and vocabulary versions);
  while that still holds, nothing runs.
  """
  # TensorFlow loads here, in the +PnF run's process: the parent that waits on the runs never
  # imports it (its pages would count once more in the side-by-side memory).
  from pnf_jax.data import files  # pylint: disable=g-import-not-at-top
  from pnf_jax.mllm import annotate as annotate_lib  # pylint: disable=g-import-not-at-top
  c = config.mllm
  setting = _mllm_setting(config)
  directory = sidecar_dir(config, globs[0])
  shards = files.list_shards(",".join(g for g in globs if g))
  # What the sidecars were made from. When `COMPLETE` holds the same, the annotation is not run
  # again: a run over cached answers still reads, plans and rewrites every shard.
  stats = [(os.path.basename(s), os.stat(s)) for s in shards]
  made_from = json.dumps({"shards": [(name, st.st_size, st.st_mtime_ns) for name, st in stats],
                          "settings": setting, "parser": parse.PARSER_VERSION,
                          "prompts": prompts.PROMPT_VERSION, "vocab": vocab.VOCAB_VERSION},
                         sort_keys=True)
  complete = os.path.join(directory, "COMPLETE")
  if os.path.exists(complete):
    with open(complete, encoding="utf-8") as f:
      if f.read() == made_from:
        return directory
  report = annotate_lib.annotate(shards, directory, c)
  if not report.finished:
    raise RuntimeError(f"MLLM annotation stopped early ({report.stopped or 'incomplete'}); "
                       f"re-run to continue:\n{report.table()}")
  with open(complete, "w", encoding="utf-8") as f:
    f.write(made_from)
  return directory


LABEL_ANSWERS = ("SIMULATED MLLM answers from the nuScenes annotators' labels (what a camera "
                 "shows now: types, emergency vehicles, parked, visibility, night and rain)")


def nuscenes_label_sidecars(config: ml_collections.ConfigDict) -> str:
  """PnF on nuScenes without `data.sidecar_dir`: the simulated backend's answers from the
  converted splits' labels (made once, beside the shards); a real backend is never called
  implicitly (it costs money: run tools/annotate.py and pass its folder)."""
  if config.mllm.backend != "simulated":
    raise ValueError(f"PnF with mllm.backend={config.mllm.backend!r} needs data.sidecar_dir: "
                     "annotate first (tools/annotate.py) and pass its folder")
  globs = [g for g in (config.data.train_files, config.data.eval_files,
                       config.data.test_files) if g]
  directory = ensure_sidecars(config, globs)
  logging.warning("PnF reads %s, made in %s (data.sidecar_dir names real ones).",
                  LABEL_ANSWERS, directory)
  print(f"[nuscenes] PnF reads {LABEL_ANSWERS}: {directory}", flush=True)
  return directory
