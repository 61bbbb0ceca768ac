"""Process heap policy for CPU runs: keep freed memory instead of returning it to the OS.

XLA on CPU allocates and frees its large per-call buffers on every step. glibc serves blocks of
128 KB and more with mmap and unmaps them on free, so every step page-faults and zeroes them
again (tens of millions of minor faults, a quarter of a demo run's CPU time in the kernel).
Serving them from the heap (M_MMAP_MAX = 0) and never trimming it (M_TRIM_THRESHOLD) makes a
step reuse the pages of the previous one; the process then stays at its memory high-water mark.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)


def retain_freed_memory() -> bool:
  """Applies the policy (Linux glibc only); True if it took effect."""
  if not sys.platform.startswith("linux"):
    return False
  try:
    libc = ctypes.CDLL("libc.so.6")
  except OSError:  # musl or another libc: leave the allocator alone
    return False
  return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
