"""The one parser of config variants: `--config=configs/x.py:demo,gain=constant,tiny`.

ml_collections passes what follows the colon to `get_config(arg)`; every config file reads it
with `parse_arg(arg, **defaults)`.
"""

from __future__ import annotations

import importlib.util
import os

from ml_collections import config_dict

_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")


def parse_arg(arg: str | None, **defaults) -> config_dict.ConfigDict:
  """The variant string `arg` -> a ConfigDict of `defaults`' keys with the values it sets.

  `arg` is a comma-separated list of `key=value` tokens and bare `key` tokens (a bare key sets
  a bool to True). A value takes its default's type: bool ("true"/"false"), int, float or str.
  Raises ValueError naming an unknown key, a bare key that is not a bool, or a value that does
  not convert.
  """
  values = dict(defaults)
  for token in (t.strip() for t in (arg or "").split(",")):
    if not token:
      continue
    key, has_value, text = token.partition("=")
    key = key.strip()
    if key not in defaults:
      raise ValueError(f"unknown config variant {key!r} in {arg!r}; known: "
                       f"{', '.join(sorted(defaults))}")
    kind = type(defaults[key])
    if not has_value:
      if kind is not bool:
        raise ValueError(f"config variant {key!r} needs a value ({key}=...)")
      values[key] = True
    elif kind is bool:
      if text.strip().lower() not in _TRUE + _FALSE:
        raise ValueError(f"config variant {key}={text!r}: expected true or false")
      values[key] = text.strip().lower() in _TRUE
    else:
      try:
        values[key] = kind(text.strip())
      except ValueError:
        raise ValueError(f"config variant {key}={text!r}: expected a {kind.__name__}") from None
  return config_dict.ConfigDict(values)


def has_flag(arg: str | None, key: str) -> bool:
  """Whether `arg` turns the bool variant `key` on (its last `key` or `key=true` token wins),
  for a config file that builds on another's variants."""
  on = False
  for token in (t.strip() for t in (arg or "").split(",")):
    name, has_value, text = token.partition("=")
    if name.strip() == key:
      on = not has_value or text.strip().lower() in _TRUE
  return on


def load_config_file(path: str):
  """The config module at `path`, loaded by path as ml_collections loads config files
  (configs/ is not a package)."""
  name = os.path.basename(path).rsplit(".", 1)[0] + "_config"
  spec = importlib.util.spec_from_file_location(name, path)
  if spec is None or not os.path.isfile(path):
    raise FileNotFoundError(f"no config file {path}")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def sibling_config(this_file: str, name: str):
  """The config module `name` (e.g. "womd_wayformer.py") beside `this_file`."""
  return load_config_file(os.path.join(os.path.dirname(os.path.abspath(this_file)), name))
