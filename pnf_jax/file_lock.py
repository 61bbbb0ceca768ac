"""An exclusive lock on a file (flock), for processes that share a folder.

Released when its holder exits, killed or not. Where the OS has no flock (Windows) nothing is
held: the callers' work is then merely not serialised.
"""

from __future__ import annotations

import contextlib
from typing import Iterator


class LockHeld(BlockingIOError):
  """A non-blocking `exclusive` found the lock taken by another holder (an OSError: the
  command-line tools report it in one line)."""


@contextlib.contextmanager
def exclusive(lock_path: str, blocking: bool = True) -> Iterator[None]:
  """Holds the lock on `lock_path` (made if missing); not blocking: raises LockHeld at once
  when another holder has it."""
  try:
    import fcntl  # pylint: disable=g-import-not-at-top
  except ImportError:
    yield
    return
  with open(lock_path, "a") as f:
    try:
      fcntl.flock(f, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
    except BlockingIOError:
      raise LockHeld(f"{lock_path} is held by another process") from None
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)
