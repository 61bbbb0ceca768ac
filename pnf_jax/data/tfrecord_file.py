"""TFRecord files written without TensorFlow: the record framing and its masked CRC-32C.

The synthetic generator writes its shards with this, so that the demo's data process never
imports TensorFlow (seconds of CPU before the generator processes could start). The bytes are those of `tf.io.TFRecordWriter` without compression
(tests/data/test_tfrecord_file.py compares them); tf.data reads them.

A record on disk: uint64 length, uint32 masked CRC-32C of those 8 bytes, the data, uint32 masked
CRC-32C of the data (all little-endian).
"""

from __future__ import annotations

import struct

import google_crc32c

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  """TFRecord's CRC: CRC-32C rotated right by 15 bits plus a constant (mod 2^32)."""
  crc = google_crc32c.value(data)
  return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


class TFRecordFile:
  """Writes records to a local file in TFRecord framing; a context manager, like
  `tf.io.TFRecordWriter(path)`."""

  def __init__(self, path: str):
    self._file = open(path, "wb")

  def write(self, record: bytes) -> None:
    header = struct.pack("<Q", len(record))
    self._file.write(header + struct.pack("<I", masked_crc32c(header)))
    self._file.write(record)  # not concatenated: a scenario is ~0.7 MB
    self._file.write(struct.pack("<I", masked_crc32c(record)))

  def close(self) -> None:
    self._file.close()

  def __enter__(self) -> "TFRecordFile":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
