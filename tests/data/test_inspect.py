import json
import subprocess
import sys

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


def test_inspect_cli_json(womd_fixture):
  out = subprocess.run([sys.executable, "-m", "pnf_jax.data.inspect", str(womd_fixture), "--json"],
                       capture_output=True, text=True, check=True)
  assert json.loads(out.stdout)["scenarios"] == 1
