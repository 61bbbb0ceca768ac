"""Data parallelism: the device mesh, shardings and background prefetch onto the mesh.

One way to run on many devices: `jax.jit` over a 1-D `Mesh` named "data". Batches are sharded
along their leading (scenario) axis, parameters and optimizer state are replicated. The same code
runs on one CPU, 8 fake CPU devices (tests), a multi-GPU host or a TPU pod slice; on several hosts
call `jax.distributed.initialize()` first (`pnf_jax.main --distributed`), and every process feeds
only its own share of the global batch (`process_local_batch_size`).
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Callable, Iterable, Iterator

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def make_mesh(num_devices: int = -1) -> Mesh:
  """A 1-D data-parallel mesh over the first `num_devices` devices (-1: all of them)."""
  devices = jax.devices()
  if num_devices > 0:
    if num_devices > len(devices):
      raise ValueError(f"num_devices={num_devices} but only {len(devices)} devices exist")
    devices = devices[:num_devices]
  # Auto axis: the compiler propagates the batch sharding through every op (gathers by slot
  # index in the model and metrics included); under Explicit such ops need per-op shardings.
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(AxisType.Auto,),
                       devices=devices)


def replicated(mesh: Mesh) -> NamedSharding:
  """Sharding of parameters and optimizer state: a full copy on every device."""
  return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  """Sharding of batch arrays: split along the leading (scenario) axis."""
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def process_local_batch_size(global_batch_size: int, mesh: Mesh) -> int:
  """The number of scenarios this process feeds per step.

  Raises:
    ValueError: if the global batch does not split evenly over processes and devices.
  """
  num_devices = mesh.devices.size
  if global_batch_size % num_devices:
    raise ValueError(f"batch size {global_batch_size} is not divisible by the {num_devices} "
                     "devices of the mesh")
  return global_batch_size // jax.process_count()


def to_global(tree: Any, sharding: NamedSharding) -> Any:
  """Builds global jax arrays from this process's numpy slices of a batch (a pytree)."""
  if jax.process_count() == 1:
    # This process's slices are the whole batch: one transfer of the tree costs less host time
    # than building each leaf's global array.
    return jax.device_put(jax.tree.map(np.asarray, tree), sharding)
  return jax.tree.map(
      lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def to_local(x: jax.Array) -> np.ndarray:
  """This process's rows of a batch-sharded global array, in order, as numpy."""
  if x.is_fully_addressable:
    return np.asarray(x)
  if any(s.data.shape[0] == x.shape[0] for s in x.addressable_shards) and x.shape[0] > 1:
    # Every process holds all rows: which are this process's is not in the array.
    raise ValueError(f"to_local: an array of {x.shape[0]} rows replicated over processes; "
                     "lay it out as the batch first (jax.device_put with its sharding)")
  shards = {s.index[0].start or 0: s.data for s in x.addressable_shards}
  return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)], axis=0)


class DevicePrefetcher:
  """Pulls host batches on a background thread and places them on the mesh ahead of use.

  Keeps `size` batches in flight so that parsing (tf.data) and the host-to-device copy overlap
  the previous step. An exception in the producer is re-raised in the consumer. Use as an
  iterator; call `close()` (or use it as a context manager) to stop the thread early.
  """

  _DONE = object()

  def __init__(self, batches: Iterable[Any], sharding: NamedSharding, size: int = 2):
    self._queue: queue.Queue = queue.Queue(maxsize=max(1, size))
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._produce, args=(iter(batches), sharding),
                                    daemon=True, name="device-prefetch")
    self._thread.start()

  def _produce(self, batches: Iterator[Any], sharding: NamedSharding) -> None:
    try:
      for batch in batches:
        item = (batch, to_global(batch, sharding))
        while not self._stop.is_set():
          try:
            self._queue.put(item, timeout=0.1)
            break
          except queue.Full:
            continue
        if self._stop.is_set():
          return
      self._put_final(self._DONE)
    except BaseException as e:  # re-raised in the consumer thread
      self._put_final(e)

  def _put_final(self, item: Any) -> None:
    while not self._stop.is_set():
      try:
        self._queue.put(item, timeout=0.1)
        return
      except queue.Full:
        continue

  def __iter__(self) -> "DevicePrefetcher":
    return self

  def __next__(self) -> tuple[Any, Any]:
    """Returns (host batch, global device batch)."""
    item = self.next(lambda: False)
    assert item is not None
    return item

  def next(self, stop: Callable[[], bool], poll_s: float = 0.2) -> tuple[Any, Any] | None:
    """(host batch, global device batch), or None once `stop()` is true while waiting: an
    input wait (slow storage, a stalled reader) never keeps a signal from ending the run."""
    while True:
      try:
        item = self._queue.get(timeout=poll_s)
        break
      except queue.Empty:
        if stop():
          return None
    if item is self._DONE:
      self._queue.put(item)  # keep raising StopIteration on later calls
      raise StopIteration
    if isinstance(item, BaseException):
      raise item
    return item

  def close(self) -> None:
    self._stop.set()
    self._thread.join(timeout=5)

  def __enter__(self) -> "DevicePrefetcher":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
