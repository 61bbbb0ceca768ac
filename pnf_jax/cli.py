"""Command-line entry points: a user's mistake is one line and exit status 2, a bug a traceback.

A user error is what the project raises on purpose about its input: a ValueError or OSError
(a missing path, a file where a folder belongs, a corrupt record, a wrong schema, a bad
setting) raised from this project's own code, or an OSError naming a file. Anything else
(an error inside a library, an assertion, a TypeError) is internal and keeps its traceback.
`PNF_JAX_TRACEBACK=1` shows the traceback of user errors too.
"""

from __future__ import annotations

import functools
import os
import sys
import traceback
from typing import Any, Callable

EXIT_USER_ERROR = 2
TRACEBACK_ENV = "PNF_JAX_TRACEBACK"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_OWN = tuple(os.path.join(_ROOT, d) + os.sep for d in ("pnf_jax", "tools", "configs"))


def is_user_error(e: BaseException) -> bool:
  """True for the errors the project raises about its input (see the module docstring)."""
  if not isinstance(e, (ValueError, OSError)):
    return False
  if isinstance(e, OSError) and getattr(e, "filename", None):
    return True  # open()/stat() of a path the user gave
  frames = traceback.extract_tb(e.__traceback__)
  if not frames:
    return False
  raised_in = os.path.abspath(frames[-1].filename)
  # The project's package, tools and configs, and the script being run (a tool of a checkout
  # whose package is installed from elsewhere).
  return raised_in.startswith(_OWN) or raised_in == os.path.abspath(sys.argv[0])


def user_errors_as_one_line(prog: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
  """Decorates a `main`: user errors print `prog: error: message` and exit 2."""
  def decorate(main: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(main)
    def run(*args, **kwargs):
      try:
        return main(*args, **kwargs)
      except (ValueError, OSError) as e:
        if not is_user_error(e):
          raise
        _exit_with(prog, e, _one_line(e), hint=True)
    return run
  return decorate


def _exit_with(prog: str, error: BaseException, message: str, hint: bool = False) -> None:
  """Prints `prog: error: message` and exits 2; re-raises `error` under PNF_JAX_TRACEBACK."""
  if os.environ.get(TRACEBACK_ENV):
    raise error
  suffix = f"  [{TRACEBACK_ENV}=1 shows the traceback]" if hint else ""
  print(f"{prog}: error: {message}{suffix}", file=sys.stderr, flush=True)
  sys.exit(EXIT_USER_ERROR)


def _one_line(e: BaseException) -> str:
  text = " ".join(str(e).split()) or type(e).__name__
  if len(text) > 1 and text[0] == text[-1] and text[0] in "'\"":  # a KeyError's repr
    text = text[1:-1]
  return text.replace("\\n", " ").replace("\\'", "'")


def absl_flags_parser(prog: str) -> Callable[[list[str]], list[str]]:
  """A `flags_parser` for absl's `app.run`: a bad flag or a config override that names no key
  (`--config.train.num_stepz=3`) is one line and exit 2, not absl's or ml_collections'
  traceback."""
  def parse(argv: list[str]) -> list[str]:
    from absl import flags  # pylint: disable=g-import-not-at-top
    try:
      return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as e:
      _exit_with(prog, e, _one_line(e))
  return parse


def define_config_dict(name: str, config, prog: str):
  """`config_flags.DEFINE_config_dict`, whose overrides are read from sys.argv when it is
  defined: a `--name.key=` that names no key is one line and exit 2 there too."""
  from ml_collections import config_flags  # pylint: disable=g-import-not-at-top
  try:
    return config_flags.DEFINE_config_dict(name, config)
  except (AttributeError, KeyError, TypeError, ValueError) as e:
    _exit_with(prog, e, f"--{name}: {_one_line(e)}")
