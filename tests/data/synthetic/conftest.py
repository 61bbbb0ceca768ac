"""A tiny synthetic dataset generated once per test session (a few scenarios, two shards)."""

import pytest

from pnf_jax.data.synthetic import config, writer


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory):
  """Paths of 2 train shards holding 6 synthetic scenarios (seed 7), written in-process."""
  out = tmp_path_factory.mktemp("synthetic")
  cfg = config.get_synthetic_config()
  return writer.write_dataset(str(out), "train", 6, 2, seed=7, cfg=cfg, num_workers=1)
