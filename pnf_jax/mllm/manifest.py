"""`<sidecar_dir>/mllm_manifest.json`: how a folder of sidecars was made.

It records the backend, model, simulated or not, latency k, vocabulary and prompt versions and
defect totals, so that whatever consumes the sidecars can label results (e.g. as simulated)
and refuse sidecars of another vocabulary (`check_layout`).
"""

from __future__ import annotations

import json
import os
from typing import Any

import tensorflow as tf

from pnf_jax.mllm import vocab

MANIFEST_NAME = "mllm_manifest.json"


class SidecarMismatch(ValueError):
  """Sidecars that do not fit this code (another vocabulary or layout)."""


def write_manifest(sidecar_dir: str, info: dict[str, Any]) -> str:
  path = os.path.join(sidecar_dir, MANIFEST_NAME)
  tf.io.gfile.makedirs(sidecar_dir)
  tmp = f"{path}.tmp-{os.getpid()}"
  with tf.io.gfile.GFile(tmp, "w") as f:
    json.dump(info, f, indent=1, sort_keys=True)
  tf.io.gfile.rename(tmp, path, overwrite=True)
  return path


def read_manifest(sidecar_dir: str) -> dict[str, Any] | None:
  """The manifest of a sidecar folder, or None when there is none."""
  path = os.path.join(sidecar_dir, MANIFEST_NAME)
  if not tf.io.gfile.exists(path):
    return None
  with tf.io.gfile.GFile(path) as f:
    return json.load(f)


def check_layout(manifest: dict[str, Any]) -> None:
  """Raises SidecarMismatch when sidecars were built with another vocabulary layout."""
  want = {"vocab_version": vocab.VOCAB_VERSION, "agent_multihot_dim": vocab.AGENT_MULTIHOT_DIM,
          "scene_multihot_dim": vocab.SCENE_MULTIHOT_DIM}
  for k, v in want.items():
    if manifest.get(k) != v:
      raise SidecarMismatch(f"sidecars were built with {k}={manifest.get(k)!r}, this code uses "
                            f"{v!r}: re-run tools/annotate.py (answers come from the cache)")
