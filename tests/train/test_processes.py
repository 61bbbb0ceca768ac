"""Training runs side by side in child processes: failures are reported by run name."""

import functools
import os
import subprocess
import sys

import pytest

from configs import womd_wayformer
from pnf_jax.train import demo
from pnf_jax.train import processes


def test_a_failing_run_raises_with_its_name_and_traceback(dataset, tmp_path, monkeypatch,
                                                          compilation_cache_env):
  for k, v in compilation_cache_env.items():
    monkeypatch.setenv(k, v)
  train_glob, eval_glob, sidecar_dir = dataset
  config = womd_wayformer.get_config("demo,tiny")
  good = demo.run_config(config, train_glob, eval_glob, sidecar_dir, pnf=False)
  broken = demo.run_config(config, str(tmp_path / "missing-*"), eval_glob, sidecar_dir, pnf=False)
  prepared = tmp_path / "prepared"
  with pytest.raises(processes.RunFailed) as failure:
    processes.train_side_by_side([
        processes.RunSpec("good", good, str(tmp_path / "good")),
        processes.RunSpec("broken", broken, str(tmp_path / "broken"),
                              prepare=functools.partial(os.mkdir, str(prepared)))])
  message = str(failure.value)
  assert "'broken'" in message and "missing-" in message and "Traceback" in message
  assert prepared.is_dir()  # its `prepare` ran in its process before it trained


def test_side_by_side_needs_a_core_per_run_memory_and_no_accelerator(monkeypatch):
  monkeypatch.setattr(processes.host_memory, "accelerator_plugin_installed", lambda: False)
  monkeypatch.setattr(processes, "usable_cores", lambda: 2)
  assert processes.side_by_side_possible(2)
  assert not processes.side_by_side_possible(3)
  monkeypatch.setattr(processes.host_memory, "available_memory_gb", lambda: 8.0)
  assert processes.side_by_side_possible(2, min_available_gb=8.0)
  assert not processes.side_by_side_possible(2, min_available_gb=12.0)
  monkeypatch.setattr(processes.host_memory, "available_memory_gb", lambda: None)
  assert not processes.side_by_side_possible(2, min_available_gb=12.0)
  monkeypatch.setattr(processes.host_memory, "accelerator_plugin_installed", lambda: True)
  assert not processes.side_by_side_possible(2)


def test_call_in_child_returns_the_result_or_raises_with_the_traceback():
  result, peak_mb = processes.call_in_child("sum", sum, [1, 2, 3])
  assert result == 6 and peak_mb > 0
  with pytest.raises(processes.RunFailed, match=r"(?s)'parse'.*Traceback.*ValueError"):
    processes.call_in_child("parse", int, "not a number")


def test_the_demo_module_loads_no_tensorflow():
  """The demo's waiting process (side by side) keeps TensorFlow out of its memory."""
  code = ("import sys, pnf_jax.train.demo, pnf_jax.main; "
          "assert 'tensorflow' not in sys.modules, 'tensorflow loaded'")
  subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
