"""Process heap policy for CPU runs: keep freed memory instead of returning it to the OS.

XLA on CPU allocates and frees its large per-call buffers on every step, from its worker
threads. glibc gives each thread its own arena, grown and shrunk with mprotect/munmap, and
serves blocks of 128 KB and more with mmap, unmapped on free: every step page-faults and zeroes
them again, a large share of a small step's CPU time in the kernel. With one arena
(M_ARENA_MAX = 1), no mmap'd blocks (M_MMAP_MAX = 0) and no trimming (M_TRIM_THRESHOLD) the
pages stay mapped and are reused; the process then stays at its memory high-water mark. glibc assigns arenas when a thread first
allocates, so this must run before JAX (or TensorFlow) starts its threads: before importing them.
"""

from __future__ import annotations

import ctypes
import os
import pkgutil
import sys
import threading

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
  each run every `processes.TRIM_INTERVAL_S`. True if memory was released.
  """
  libc = _glibc()
  return libc is not None and bool(libc.malloc_trim(0))


def available_memory_gb() -> float | None:
  """Memory the OS can give without swapping (Linux MemAvailable), or None where unknown."""
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) / 2**20  # kB -> 2**30 bytes
  except OSError:
    pass
  return None


def _proc_children() -> dict[int, list[int]]:
  """Linux: parent pid -> its child pids, from /proc/<pid>/stat."""
  children: dict[int, list[int]] = {}
  for entry in os.listdir("/proc"):
    if not entry.isdigit():
      continue
    try:
      with open(f"/proc/{entry}/stat") as f:
        stat = f.read()
    except OSError:  # exited meanwhile
      continue
    ppid = int(stat[stat.rfind(")") + 2:].split()[1])  # the name may hold spaces
    children.setdefault(ppid, []).append(int(entry))
  return children


def _rss_and_pss_kb(pid: int) -> tuple[int, int]:
  fields = {}
  try:
    with open(f"/proc/{pid}/smaps_rollup") as f:
      for line in f:
        key, _, value = line.partition(":")
        if key in ("Rss", "Pss"):
          fields[key] = int(value.split()[0])
  except OSError:
    pass
  return fields.get("Rss", 0), fields.get("Pss", 0)


_PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024 if hasattr(os, "sysconf") else 4


def _rss_kb(pid: int) -> int:
  """RSS from /proc/<pid>/statm: a counter the kernel keeps, so O(1) (smaps_rollup walks the
  page tables, which costs kernel time per read)."""
  try:
    with open(f"/proc/{pid}/statm") as f:
      return int(f.read().split()[1]) * _PAGE_KB
  except (OSError, IndexError, ValueError):
    return 0


def _tree(pid: int) -> list[int]:
  """`pid` and all its descendants."""
  children = _proc_children()
  todo, tree = [pid], []
  while todo:
    p = todo.pop()
    tree.append(p)
    todo.extend(children.get(p, ()))
  return tree


def process_tree_memory_mb(pid: int | None = None) -> tuple[float, float] | None:
  """(RSS, PSS) in MB summed over `pid` (default: this process) and all its descendants, or
  None where /proc/<pid>/smaps_rollup is missing (not Linux 4.14+).

  RSS counts the pages of shared libraries (TensorFlow's and XLA's) once per process;
  PSS splits each shared page between the processes that map it, so the PSS sum is the tree's
  share of physical memory.
  """
  pid = os.getpid() if pid is None else pid
  if not os.path.exists(f"/proc/{pid}/smaps_rollup"):
    return None
  rss = pss = 0
  for p in _tree(pid):
    r, s = _rss_and_pss_kb(p)
    rss, pss = rss + r, pss + s
  return rss / 1024, pss / 1024


class TreeMemoryPeak:
  """Samples the process tree's summed RSS every `interval_s` in a daemon thread while in a
  `with` block; `rss_mb` / `pss_mb` are the peaks of the sums (None where they cannot be
  measured).

  RSS comes from the kernel's counters (cheap); PSS from smaps_rollup, read only when the RSS
  sum passes its last reading's high by `pss_margin` (and on entry and exit), so the PSS peak
  is the PSS at the RSS peaks, within that margin: reading smaps_rollup at every sample would
  take kernel time from the runs being measured.
  """

  def __init__(self, interval_s: float = 0.5, pss_margin: float = 0.01):
    self.interval_s = interval_s
    self.pss_margin = pss_margin
    self.rss_mb: float | None = None
    self.pss_mb: float | None = None
    self._rss_at_pss_mb = 0.0  # the largest RSS sum at which PSS was read
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, name="tree-memory-peak", daemon=True)

  def _read_pss(self) -> None:
    got = process_tree_memory_mb()
    if got is not None:
      self.rss_mb = max(self.rss_mb or 0.0, got[0])
      self.pss_mb = max(self.pss_mb or 0.0, got[1])
      self._rss_at_pss_mb = max(self._rss_at_pss_mb, got[0])

  def _sample(self) -> None:
    if self.pss_mb is None:  # not measurable here (see process_tree_memory_mb)
      return
    rss = sum(_rss_kb(p) for p in _tree(os.getpid())) / 1024
    self.rss_mb = max(self.rss_mb, rss)
    if rss > self._rss_at_pss_mb * (1.0 + self.pss_margin):
      self._read_pss()

  def _run(self) -> None:
    while not self._stop.wait(self.interval_s):
      self._sample()

  def __enter__(self) -> "TreeMemoryPeak":
    self._read_pss()
    self._thread.start()
    return self

  def __exit__(self, *exc) -> None:
    self._stop.set()
    self._thread.join()
    self._read_pss()
