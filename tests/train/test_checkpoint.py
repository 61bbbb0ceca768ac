"""Checkpointer: round trip onto the mesh, retention of latest + best, tmp folders, SIGTERM."""

import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pnf_jax.train import checkpoint, parallel


def _state(value: float):
  return {"w": jnp.full((4, 3), value, jnp.float32), "step": jnp.int32(value),
          "key": jax.random.key(int(value))}


def _position(step: int) -> checkpoint.DataPosition:
  return checkpoint.DataPosition(step=step, batches_consumed=step, data_seed=7, process_count=1)


def test_round_trip_restores_values_position_and_sharding(tmp_path):
  mesh = parallel.make_mesh()
  state = jax.device_put(_state(3.0), parallel.replicated(mesh))
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=2) as ckpt:
    ckpt.save(3, state, _position(3))
    ckpt.wait_until_finished()
    abstract = checkpoint.with_sharding(jax.eval_shape(lambda: _state(0.0)),
                                        parallel.replicated(mesh))
    restored, position = ckpt.restore(3, abstract)
  np.testing.assert_array_equal(restored["w"], np.full((4, 3), 3.0))
  assert int(restored["step"]) == 3
  np.testing.assert_array_equal(jax.random.key_data(restored["key"]),
                                jax.random.key_data(jax.random.key(3)))
  assert position == _position(3)
  assert restored["w"].sharding == parallel.replicated(mesh)
  assert len(restored["w"].sharding.device_set) == jax.device_count()


def test_saving_a_replicated_state_runs_no_device_programs(tmp_path):
  """On one process each replicated array is written from one device: no per-device slicing
  (orbax's replica-parallel default compiles and runs a slice per array and device)."""
  mesh = parallel.make_mesh()
  assert len(mesh.devices.flat) == 8
  # Shapes that split evenly over 8 replicas (what replica-parallel saving needs) and that no
  # other test uses, so that a compile is not hidden by JAX's in-memory cache.
  state = jax.device_put({"a": jnp.ones((24, 11)), "b": jnp.ones((7, 5, 16))},
                         parallel.replicated(mesh))
  compiles = []

  def on_event(event, duration_secs, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
      compiles.append(duration_secs)

  jax.monitoring.register_event_duration_secs_listener(on_event)
  try:
    with checkpoint.Checkpointer(str(tmp_path), max_to_keep=1) as ckpt:
      ckpt.save(1, state, _position(1))
      ckpt.wait_until_finished()
  finally:
    jax.monitoring.unregister_event_duration_listener(on_event)
  assert not compiles
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=1) as ckpt:
    restored, _ = ckpt.restore(1, checkpoint.with_sharding(jax.eval_shape(lambda: state),
                                                           parallel.replicated(mesh)))
  np.testing.assert_array_equal(restored["b"], np.ones((7, 5, 16)))


@pytest.mark.parametrize("mode,best", [("min", 30), ("max", 10)])
def test_keeps_latest_and_best(tmp_path, mode, best):
  metrics = {10: 3.0, 20: None, 30: 1.0, 40: None, 50: 2.0, 60: None}
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=2, best_metric="minADE",
                               best_mode=mode) as ckpt:
    for step, value in metrics.items():
      ckpt.save(step, _state(step), _position(step),
                metrics=None if value is None else {"minADE": value})
    ckpt.wait_until_finished()
    assert ckpt.all_steps() == sorted({best, 50, 60})
    assert ckpt.latest_step() == 60
    assert ckpt.best_step() == best
    assert ckpt.resolve_step("best") == best
    assert ckpt.resolve_step("latest") == 60
    assert ckpt.resolve_step("50") == 50
    with pytest.raises(FileNotFoundError, match="saved steps"):
      ckpt.resolve_step("20")


def test_interrupted_save_is_ignored(tmp_path):
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=3) as ckpt:
    ckpt.save(1, _state(1.0), _position(1))
  # What a SIGKILL in the middle of an async save leaves behind.
  os.makedirs(tmp_path / "2.orbax-checkpoint-tmp-1234" / "state")
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=3) as ckpt:
    assert ckpt.latest_step() == 1
    _, position = ckpt.restore(1, jax.eval_shape(lambda: _state(0.0)))
  assert position.step == 1


def test_empty_folder_has_no_latest_and_explains(tmp_path):
  with checkpoint.Checkpointer(str(tmp_path), max_to_keep=1) as ckpt:
    assert ckpt.latest_step() is None
    with pytest.raises(FileNotFoundError, match="no checkpoint 'latest'"):
      ckpt.resolve_step("latest")


def test_bad_options_are_rejected(tmp_path):
  with pytest.raises(ValueError, match="best_mode"):
    checkpoint.Checkpointer(str(tmp_path), max_to_keep=1, best_mode="lowest")
  with pytest.raises(ValueError, match="max_to_keep"):
    checkpoint.Checkpointer(str(tmp_path), max_to_keep=0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_preemption_guard_turns_sigterm_and_sigint_into_a_flag(sig):
  before = signal.getsignal(sig)
  with checkpoint.PreemptionGuard() as guard:
    assert not guard.requested
    os.kill(os.getpid(), sig)
    assert guard.requested and guard.signal_name == signal.Signals(sig).name
    if sig == signal.SIGINT:  # a second Ctrl-C does not wait for the checkpoint
      with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), sig)
  assert signal.getsignal(sig) is before
