"""A tiny synthetic dataset generated once per test session (a few scenarios, two shards)."""

import pytest

from pnf_jax.data.synthetic import config, writer

NUM_SCENARIOS = 24


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory):
  """Paths of 2 train shards holding 24 synthetic scenarios (seed 7), written in-process."""
  out = tmp_path_factory.mktemp("synthetic")
  cfg = config.get_synthetic_config()
  return writer.write_dataset(str(out), "train", NUM_SCENARIOS, 2, seed=7, cfg=cfg, num_workers=1)


def read_examples(paths):
  """(features dict of numpy arrays, hidden record) for every scenario of the shards."""
  import tensorflow as tf

  from pnf_jax.data import womd_spec
  from pnf_jax.data.synthetic import hidden

  out = []
  for path in paths:
    records = iter(hidden.read_hidden(path))
    ds = tf.data.TFRecordDataset(path).batch(64).map(
        lambda r: tf.io.parse_example(r, womd_spec.parsing_spec()))
    for batch in ds:
      b = {k: v.numpy() for k, v in batch.items()}
      for i in range(b["scenario/id"].shape[0]):
        out.append(({k: v[i] for k, v in b.items()}, next(records)))
  return out


@pytest.fixture(scope="session")
def synthetic_examples(synthetic_shards):
  """(features dict of numpy arrays, hidden record) for every scenario of the fixture shards."""
  return read_examples(synthetic_shards)
