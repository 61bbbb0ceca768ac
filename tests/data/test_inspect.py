import json
import subprocess
import sys

import tensorflow as tf

from pnf_jax.data import inspect
from tests.data import womd_records


def test_inspect_reports_the_real_record(womd_fixture):
  summary = inspect.summarise(str(womd_fixture))
  assert summary["scenarios"] == 1 and summary["bad_records"] == []
  assert summary["format"] == {"v1.0/v1.1 (20000 roadgraph samples)": 1}
  assert summary["tracks_to_predict_by_type"] == {"unset": 0, "vehicle": 7, "pedestrian": 0,
                                                  "cyclist": 1, "other": 0}
  assert summary["valid_agents_by_type"]["vehicle"] == 119
  assert summary["valid_agents_by_type"]["pedestrian"] == 8
  assert summary["sdc"] == 1 and summary["objects_of_interest"] == 2
  assert summary["roadgraph_samples_by_type"]["lane_surface_street"] == 6323
  assert summary["traffic_lights_current"] == 11


def test_inspect_lists_bad_records_and_keeps_going(womd_fixture, tmp_path):
  (example,) = womd_records.read_examples(womd_fixture)
  broken = womd_records.variant(example, lambda f: f.pop("state/future/y"))
  path = womd_records.write_records(tmp_path / "mixed.tfrecord", [example, broken, example])
  summary = inspect.summarise(str(path))
  assert summary["scenarios"] == 2
  assert len(summary["bad_records"]) == 1 and "record 1" in summary["bad_records"][0]
  assert "state/future/y" in summary["bad_records"][0]


def test_inspect_reads_on_past_every_kind_of_bad_record(womd_fixture, tmp_path, capsys):
  """Undecodable and wrong-schema records, first ones included, and a CRC failure: each listed
  by kind, the good records all counted, a non-zero exit."""
  (example,) = womd_records.read_examples(womd_fixture)
  not_womd = tf.train.Example()
  not_womd.features.feature["scenario/id"].bytes_list.value.append(b"x")
  first = tmp_path / "a.tfrecord"
  with tf.io.TFRecordWriter(str(first)) as writer:
    for raw in (b"\xff\x00 not a proto", not_womd.SerializeToString(),
                example.SerializeToString(),
                womd_records.variant(example, lambda f: f.pop("state/id")).SerializeToString(),
                example.SerializeToString()):
      writer.write(raw)
  crc = tmp_path / "b.tfrecord"
  womd_records.write_records(crc, [example, example])
  data = bytearray(crc.read_bytes())
  data[len(data) * 3 // 4] ^= 0xFF  # inside record 1's payload
  crc.write_bytes(bytes(data))
  empty = tmp_path / "c.tfrecord"
  empty.write_bytes(b"")
  summary = inspect.summarise(f"{first},{crc},{empty}")
  assert summary["scenarios"] == 3  # a's records 2 and 4, b's record 0
  assert summary["bad_records_by_kind"] == {"undecodable": 1, "schema": 2, "crc": 1,
                                            "empty": 1}
  bad = "\n".join(summary["bad_records"])
  assert "a.tfrecord: record 0" in bad and "a.tfrecord: record 1" in bad
  assert "a.tfrecord: record 3" in bad and "state/id" in bad and "b.tfrecord: record 1" in bad
  assert inspect.main([f"{first},{crc},{empty}"]) == 1
  assert ("bad records: 5 (crc 1, empty 1, schema 2, undecodable 1)"
          in capsys.readouterr().out)


def test_inspect_cli_json(womd_fixture):
  out = subprocess.run([sys.executable, "-m", "pnf_jax.data.inspect", str(womd_fixture), "--json"],
                       capture_output=True, text=True, check=True)
  assert json.loads(out.stdout)["scenarios"] == 1
