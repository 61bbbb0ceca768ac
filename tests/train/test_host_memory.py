"""The CPU heap policy (pnf_jax/train/host_memory.py), read back from glibc's malloc_info."""

import re
import subprocess
import sys
import time

import pytest

from pnf_jax.train import host_memory

# Four threads (like XLA's workers), one after the other, each keep a 64 MB block; glibc then reports its arenas and
# the blocks it served with mmap (each such block is faulted in again after every free).
_CHILD = """
import ctypes, sys, tempfile, threading
from pnf_jax.train import host_memory
if sys.argv[1] == "retain":
  assert host_memory.retain_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.fopen.restype = ctypes.c_void_p
libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
libc.fclose.argtypes = [ctypes.c_void_p]
kept = []
def work():
  kept.append(libc.malloc(64 << 20))
for _ in range(4):  # one after the other: each new thread picks its arena on its first malloc
  t = threading.Thread(target=work); t.start(); t.join()
path = tempfile.mktemp()
f = libc.fopen(path.encode(), b"w")
libc.malloc_info(0, f)
libc.fclose(f)
print(open(path).read())
"""


def _malloc_info(mode: str) -> tuple[int, int]:
  """(arenas, bytes served by mmap) in a child process."""
  xml = subprocess.run([sys.executable, "-c", _CHILD, mode], check=True, capture_output=True,
                       text=True).stdout
  arenas = len(re.findall(r"<heap nr=", xml))
  mmapped = int(re.search(r'<total type="mmap" count="\d+" size="(\d+)"', xml).group(1))
  return arenas, mmapped


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a glibc policy")
def test_retained_heap_uses_one_arena_and_no_mmapped_blocks():
  arenas, mmapped = _malloc_info("plain")
  assert arenas > 1 and mmapped >= 4 * (64 << 20)  # default: thread arenas, big blocks mmapped
  arenas, mmapped = _malloc_info("retain")
  assert arenas == 1 and mmapped < (64 << 20)  # only what the interpreter mapped before


_RELEASE_CHILD = """
import ctypes, os
from pnf_jax.train import host_memory
assert host_memory.retain_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
blocks = [libc.malloc(1 << 20) for _ in range(256)]  # 256 MB in the heap, touched
for b in blocks:
  ctypes.memset(b, 1, 1 << 20)
keep = libc.malloc(1 << 20)  # a live block above them: the heap's top cannot simply shrink
for b in blocks:
  libc.free(b)
held = rss()
released = host_memory.release_free_memory()
print(released, held >> 20, rss() >> 20)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_release_returns_the_retained_free_memory_to_the_os():
  out = subprocess.run([sys.executable, "-c", _RELEASE_CHILD], check=True, capture_output=True,
                       text=True).stdout.split()
  released, held_mb, after_mb = out[0] == "True", int(out[1]), int(out[2])
  assert released and held_mb - after_mb > 200, (held_mb, after_mb)


@pytest.mark.skipif(host_memory.process_tree_memory_mb() is None,
                    reason="needs Linux /proc/<pid>/smaps_rollup")
def test_tree_memory_peak_counts_the_children_and_reads_pss_only_at_new_highs(monkeypatch):
  pss_reads = []
  read = host_memory.TreeMemoryPeak._read_pss
  monkeypatch.setattr(host_memory.TreeMemoryPeak, "_read_pss",
                      lambda self: pss_reads.append(1) or read(self))
  before_rss, before_pss = host_memory.process_tree_memory_mb()
  child = ("import sys, time; import numpy as np; a = np.ones(40_000_000); "  # 320 MB, touched
           "print('ready', flush=True); time.sleep(60)")
  with host_memory.TreeMemoryPeak(interval_s=0.05) as peak:
    time.sleep(0.5)  # ten samples of a tree that does not grow: no smaps_rollup read
    steady_reads = len(pss_reads)
    p = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
      assert p.stdout.readline().strip() == "ready"
      rss, pss = host_memory.process_tree_memory_mb()
      time.sleep(0.3)  # samples while the child holds its array
    finally:
      p.kill()
      p.wait()
  assert steady_reads <= 2  # on entry (and one stray growth of this process at most), not 10
  assert rss - before_rss > 300
  assert peak.rss_mb >= rss - 1.0 and peak.pss_mb <= peak.rss_mb
  # Read at the child's high, not only on entry and exit (both some 320 MB lower). Set against
  # the tree's PSS while the child held its array, not against `before_pss`: this process
  # alone (3.1 GB late in the suite) can free tens of MB in between.
  assert peak.pss_mb >= pss - 50
  assert 0 < pss <= rss
