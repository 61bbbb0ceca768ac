"""Process heap policy for CPU runs: keep freed memory instead of returning it to the OS.

XLA on CPU allocates and frees its large per-call buffers on every step, from its worker
threads. glibc gives each thread its own arena, grown and shrunk with mprotect/munmap, and
serves blocks of 128 KB and more with mmap, unmapped on free: every step page-faults and zeroes
them again. Measured on the demo's train step (2-core x86_64): about 51,000 minor faults and
0.07 s of kernel time per step (a quarter of its CPU time); with one arena (M_ARENA_MAX = 1),
no mmap'd blocks (M_MMAP_MAX = 0) and no trimming (M_TRIM_THRESHOLD) 5,100 faults and 0.008 s.
The process then stays at its memory high-water mark. glibc assigns arenas when a thread first
allocates, so this must run before JAX (or TensorFlow) starts its threads: before importing them.
"""

from __future__ import annotations

import ctypes
import pkgutil
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc's mallopt parameters (malloc.h)


def accelerator_plugin_installed() -> bool:
  """Whether a JAX GPU or TPU plugin is installed (checked without importing JAX)."""
  return any(m.name.startswith(("jax_cuda", "jax_rocm", "libtpu"))
             for m in pkgutil.iter_modules())


def _glibc():
  """glibc, or None (not Linux, or musl or another libc: leave the allocator alone)."""
  if not sys.platform.startswith("linux"):
    return None
  try:
    return ctypes.CDLL("libc.so.6")
  except OSError:
    return None


def retain_freed_memory() -> bool:
  """Applies the policy (Linux glibc only); True if it took effect."""
  libc = _glibc()
  if libc is None:
    return False
  settings = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1))
  return all([bool(libc.mallopt(parameter, value)) for parameter, value in settings])


def retain_freed_memory_on_cpu() -> bool:
  """The policy of `python -m pnf_jax.main` and the benchmarks: applied where no GPU/TPU plugin
  is installed (an accelerator's buffers are not in this heap); True if it took effect."""
  return not accelerator_plugin_installed() and retain_freed_memory()


def release_free_memory() -> bool:
  """Returns the heap's free pages to the OS now (glibc `malloc_trim`), whatever the policy.

  Under the retain policy the heap keeps its high-water mark; where processes' memory adds up
  (the demo's side-by-side runs) this hands the free part back: the idle parent calls it once,
  each run every `train_process.TRIM_INTERVAL_S`. True if memory was released.
  """
  libc = _glibc()
  return libc is not None and bool(libc.malloc_trim(0))
