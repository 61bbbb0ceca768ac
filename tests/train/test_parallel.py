"""Mesh, batch sharding and the background device prefetcher."""

import threading
import time

import jax
import numpy as np
import pytest

from pnf_jax.train import parallel


def test_mesh_sizes():
  assert parallel.make_mesh().devices.size == jax.device_count() == 8
  assert parallel.make_mesh(2).devices.size == 2
  with pytest.raises(ValueError, match="only 8 devices"):
    parallel.make_mesh(9)


def test_batches_split_over_devices_and_come_back_in_order():
  mesh = parallel.make_mesh()
  tree = {"a": np.arange(16 * 3, dtype=np.float32).reshape(16, 3), "b": np.arange(16) % 2 == 0}
  glob = parallel.to_global(tree, parallel.batch_sharded(mesh))
  assert glob["a"].sharding.spec == jax.sharding.PartitionSpec("data")
  assert {s.data.shape for s in glob["a"].addressable_shards} == {(2, 3)}
  np.testing.assert_array_equal(parallel.to_local(glob["a"]), tree["a"])
  np.testing.assert_array_equal(parallel.to_local(glob["b"]), tree["b"])


def test_batch_size_must_divide_over_devices():
  mesh = parallel.make_mesh()
  assert parallel.process_local_batch_size(16, mesh) == 16
  with pytest.raises(ValueError, match="not divisible by the 8 devices"):
    parallel.process_local_batch_size(12, mesh)


def test_prefetcher_keeps_order_and_ends():
  mesh = parallel.make_mesh()
  host = [np.full((8, 2), i, np.float32) for i in range(5)]
  with parallel.DevicePrefetcher(host, parallel.batch_sharded(mesh), size=2) as stream:
    got = [(h, parallel.to_local(d)) for h, d in stream]
  assert [int(h[0, 0]) for h, _ in got] == list(range(5))
  for (h, d) in got:
    np.testing.assert_array_equal(h, d)


def test_prefetcher_reraises_producer_errors():
  def batches():
    yield np.zeros((8,), np.float32)
    raise OSError("corrupt shard")

  stream = parallel.DevicePrefetcher(batches(), parallel.batch_sharded(parallel.make_mesh()))
  next(stream)
  with pytest.raises(OSError, match="corrupt shard"):
    next(stream)
  stream.close()


def test_prefetcher_close_stops_an_endless_stream():
  def endless():
    while True:
      yield np.zeros((8,), np.float32)

  stream = parallel.DevicePrefetcher(endless(), parallel.batch_sharded(parallel.make_mesh()))
  next(stream)
  stream.close()
  assert not stream._thread.is_alive()  # pylint: disable=protected-access


def test_a_stop_request_ends_an_input_wait_within_a_poll():
  never = threading.Event()

  def stalled():  # a reader that never delivers (an empty epoch loop, a hung mount)
    never.wait()
    yield np.zeros((8,), np.float32)

  stream = parallel.DevicePrefetcher(stalled(), parallel.batch_sharded(parallel.make_mesh()))
  stop_at = time.monotonic() + 0.3
  t0 = time.monotonic()
  assert stream.next(stop=lambda: time.monotonic() > stop_at, poll_s=0.05) is None
  assert time.monotonic() - t0 < 2.0
  never.set()
  stream.close()
