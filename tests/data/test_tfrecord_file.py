"""TFRecord files written without TensorFlow: the same bytes as TensorFlow's writer."""

import subprocess
import sys

import numpy as np
import tensorflow as tf

from pnf_jax.data import tfrecord_file


def _records() -> list[bytes]:
  rng = np.random.default_rng(0)
  sizes = [0, 1, 7, 127, 128, 255, 256, 65_537, 300_000]
  return [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in sizes]


def test_files_equal_tensorflows_and_read_back(tmp_path):
  records = _records()
  ours, theirs = tmp_path / "ours.tfrecord", tmp_path / "theirs.tfrecord"
  with tfrecord_file.TFRecordFile(str(ours)) as w:
    for r in records:
      w.write(r)
  with tf.io.TFRecordWriter(str(theirs)) as w:
    for r in records:
      w.write(r)
  assert ours.read_bytes() == theirs.read_bytes()
  read = [bytes(r) for r in tf.data.TFRecordDataset(str(ours)).as_numpy_iterator()]
  assert read == records


def test_a_flipped_byte_fails_tensorflows_check(tmp_path):
  path = tmp_path / "x.tfrecord"
  with tfrecord_file.TFRecordFile(str(path)) as w:
    w.write(b"scenario bytes")
  data = bytearray(path.read_bytes())
  data[14] ^= 1  # in the payload, after the 12-byte header
  path.write_bytes(bytes(data))
  try:
    list(tf.data.TFRecordDataset(str(path)).as_numpy_iterator())
  except tf.errors.DataLossError:
    return
  raise AssertionError("the corrupt record was read")


def test_the_synthetic_writer_loads_no_tensorflow(tmp_path):
  """The demo's data process generates and writes its shards without TensorFlow."""
  code = ("import sys, pnf_jax.train.demo\n"
          "from pnf_jax.data.synthetic import config, writer\n"
          f"writer.write_dataset({str(tmp_path)!r}, 'train', 2, 1, 0, config.get_synthetic_config())\n"
          "assert 'tensorflow' not in sys.modules, 'tensorflow loaded'")
  subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
  shard = tmp_path / "train.tfrecord-00000-of-00001"
  assert len(list(tf.data.TFRecordDataset(str(shard)).as_numpy_iterator())) == 2
