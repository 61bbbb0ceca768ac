"""tests/train: a persistent XLA compilation cache shared by this session and its subprocesses.

The training tests build the same jitted steps several times (fresh runs, resumed runs, the
`python -m pnf_jax.main` subprocesses); with the cache, identical programs compile once.
"""

import os

import jax
import pytest


@pytest.fixture(scope="session")
def compilation_cache_env(tmp_path_factory) -> dict[str, str]:
  """Turns the cache on here and returns the environment that turns it on in a subprocess."""
  cache_dir = str(tmp_path_factory.mktemp("xla_cache"))
  jax.config.update("jax_compilation_cache_dir", cache_dir)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  return {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache_dir,
          "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
          "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
          "JAX_NUM_CPU_DEVICES": str(jax.device_count()),
          "JAX_PLATFORMS": "cpu", "TF_CPP_MIN_LOG_LEVEL": "2"}


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory) -> tuple[str, str]:
  """(data dir, sidecar dir): a small synthetic WOMD dataset with simulated MLLM sidecars,
  made by the demo's helpers."""
  from configs import womd_wayformer  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import demo, sidecars  # pylint: disable=g-import-not-at-top
  config = womd_wayformer.get_config("demo,tiny")
  config.demo.data_dir = str(tmp_path_factory.mktemp("synthetic"))
  splits = demo.ensure_dataset(config)
  sidecar_dir = sidecars.ensure_sidecars(config, splits)
  return config.demo.data_dir, sidecar_dir


@pytest.fixture(scope="session")
def tiny_demo_dir(tiny_demo) -> str:
  return tiny_demo[0]


@pytest.fixture(scope="session")
def dataset(tiny_demo) -> tuple[str, str, str]:
  """(train glob, eval glob, sidecar dir) of the tiny demo dataset."""
  data_dir, sidecar_dir = tiny_demo
  return (os.path.join(data_dir, "train.tfrecord-*"),
          os.path.join(data_dir, "validation.tfrecord-*"), sidecar_dir)
