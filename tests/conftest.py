"""Test-wide set-up: 8 fake CPU devices for the multi-device tests, quiet TF, shared/ fixtures."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402
import pytest  # noqa: E402

# Must run before any computation creates the CPU backend.
jax.config.update("jax_num_cpu_devices", 8)

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"
WOMD_FIXTURE = SHARED / "fixtures" / "womd" / "motion_data_one_example.tfrecord"


@pytest.fixture(scope="session")
def womd_fixture() -> pathlib.Path:
  """The real one-scenario WOMD record from shared/; skips where shared/ is absent."""
  if not WOMD_FIXTURE.exists():
    pytest.skip(f"shared fixture not found: {WOMD_FIXTURE}")
  return WOMD_FIXTURE
