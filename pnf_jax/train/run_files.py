"""A run's files, through `tf.io.gfile`: a workdir may be local, `gs://` or any filesystem TF has.

Every write the loop makes into its workdir (config, metrics, metric records and their
exchange between processes, pictures, predictions, the nuScenes tables) goes through here;
checkpoints go through orbax (etils epath) and TensorBoard through tf.summary, which take the
same paths. A file is written under a temporary name and renamed, so that a reader never sees
half of one. Object stores have no append, so `append_line` rewrites the file: the files it
serves (one line per evaluation) stay small. TensorFlow loads at the first call, not at import:
the demo's parent process imports the logs but never loads TensorFlow.
"""

from __future__ import annotations

import io
import os
from typing import Any

import numpy as np


def _gfile():
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  return tf.io.gfile


def absolute(path: str) -> str:
  """`path` made absolute when it is local; a URL (gs://...) as it is."""
  return path if "://" in path else os.path.abspath(path)


def makedirs(path: str) -> None:
  _gfile().makedirs(path)


def exists(path: str) -> bool:
  return _gfile().exists(path)


def isdir(path: str) -> bool:
  return _gfile().isdir(path)


def listdir(path: str) -> list[str]:
  """The names in folder `path` ([] when it does not exist)."""
  return [n.rstrip("/") for n in _gfile().listdir(path)] if isdir(path) else []


def write(path: str, data: bytes | str) -> str:
  """Writes `data` to `path` (its folder made), under a temporary name then renamed."""
  makedirs(os.path.dirname(path) or ".")
  tmp = f"{path}.tmp-{os.getpid()}"
  gfile = _gfile()
  with gfile.GFile(tmp, "wb" if isinstance(data, bytes) else "w") as f:
    f.write(data)
  gfile.rename(tmp, path, overwrite=True)
  return path


def read(path: str, binary: bool = False) -> bytes | str:
  with _gfile().GFile(path, "rb" if binary else "r") as f:
    return f.read()


def append_line(path: str, line: str) -> None:
  """Adds `line` (and a newline) at the end of text file `path`."""
  old = read(path) if exists(path) else ""
  write(path, f"{old}{line}\n")


def save_npz(path: str, save: Any) -> str:
  """Writes the .npz that `save(file)` produces (`np.savez_compressed`, an accumulator's
  `save`) to `path`."""
  buffer = io.BytesIO()
  save(buffer)
  return write(path, buffer.getvalue())


def load_npz(path: str, load: Any = np.load) -> Any:
  """`load(file)` of the .npz at `path` (default: np.load)."""
  return load(io.BytesIO(read(path, binary=True)))
