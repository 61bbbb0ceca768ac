"""TensorBoard scalars are readable back; metrics JSON per evaluation; progress rates."""

import glob
import json
import math

import tensorflow as tf

from pnf_jax.train import logs


def _events(logdir):
  out = {}
  for path in glob.glob(f"{logdir}/events.out.tfevents.*"):
    for event in tf.compat.v1.train.summary_iterator(path):
      for value in event.summary.value:
        out[(value.tag, event.step)] = (tf.make_ndarray(value.tensor),
                                        value.metadata.plugin_data.plugin_name)
  return out


def test_scalars_land_in_event_files(tmp_path):
  writer = logs.ScalarWriter(str(tmp_path))
  writer.write_scalars(3, {"train/loss": 1.5, "train/bad": math.nan})
  writer.write_text(0, "config", "lr=1")
  writer.close()
  events = _events(tmp_path)
  value, plugin = events[("train/loss", 3)]
  assert float(value) == 1.5 and plugin == "scalars"
  assert ("train/bad", 3) not in events  # non-finite values are skipped
  assert events[("config", 0)][1] == "text"


def test_disabled_writer_writes_nothing(tmp_path):
  writer = logs.ScalarWriter(str(tmp_path / "tb"), enabled=False)
  writer.write_scalars(1, {"a": 1.0})
  writer.close()
  assert not (tmp_path / "tb").exists()


def test_metrics_json_per_evaluation(tmp_path):
  path = logs.write_metrics_json(str(tmp_path), "eval", 10,
                                          {"minADE": 1.25, "mAP": math.inf}, extra={"n": 3})
  record = json.loads(open(path).read())
  assert path.endswith("eval/metrics_eval_10.json")
  assert record["step"] == 10 and record["n"] == 3
  assert record["metrics"] == {"minADE": 1.25, "mAP": None}
  logs.write_metrics_json(str(tmp_path), "eval", 20, {"minADE": 1.0})
  lines = (tmp_path / "eval" / "metrics.jsonl").read_text().splitlines()
  assert [json.loads(l)["step"] for l in lines] == [10, 20]


def test_progress_rates_count_examples():
  progress = logs.Progress(10, 0, examples_per_step=4, enabled=False)
  rates = progress.rates(5)
  assert rates["examples_per_sec"] == 4 * rates["steps_per_sec"] > 0


def test_progress_lines_name_their_run_when_it_has_a_label(capsys):
  logs.Progress(10, 0, examples_per_step=4, enabled=False).write("step 5: minADE 1")
  logs.Progress(10, 0, 4, enabled=False, description="pnf").write("step 5: minADE 1")
  assert capsys.readouterr().err.splitlines() == ["step 5: minADE 1", "[pnf] step 5: minADE 1"]
