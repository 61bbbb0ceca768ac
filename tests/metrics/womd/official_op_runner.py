"""Runs the official WOMD `MotionMetrics` TF op on cases stored in an .npz (reference only).

Not part of the project: it needs the wheel `waymo-open-dataset-tf-2-12-0==1.6.7` in a
separate Python 3.10 environment with tensorflow-cpu 2.13 (see shared/notes/METRICS.md).
Usage: `python official_op_runner.py cases.npz out.json`. Case i's arrays are stored as
`<i>/<argument name>`; the output is a list of {breakdown name: {metric: value}}.
"""

import json
import sys

import numpy as np
import tensorflow as tf
from google.protobuf import text_format
from waymo_open_dataset.metrics.ops import py_metrics_ops
from waymo_open_dataset.metrics.python import config_util_py
from waymo_open_dataset.protos import motion_metrics_pb2

CONFIG = """
track_steps_per_second: 10 prediction_steps_per_second: 2 track_history_samples: 10
track_future_samples: 80 speed_lower_bound: 1.4 speed_upper_bound: 11.0
speed_scale_lower: 0.5 speed_scale_upper: 1.0
step_configurations { measurement_step: 5 lateral_miss_threshold: 1.0 longitudinal_miss_threshold: 2.0 }
step_configurations { measurement_step: 9 lateral_miss_threshold: 1.8 longitudinal_miss_threshold: 3.6 }
step_configurations { measurement_step: 15 lateral_miss_threshold: 3.0 longitudinal_miss_threshold: 6.0 }
max_predictions: 6
"""


def main(src, dst):
  config = motion_metrics_pb2.MotionMetricsConfig()
  text_format.Parse(CONFIG, config)
  names = config_util_py.get_breakdown_names_from_motion_config(config)
  data = np.load(src, allow_pickle=False)
  num = int(data["num_cases"])
  results = []
  for i in range(num):
    g = lambda k: data[f"{i}/{k}"]
    out = py_metrics_ops.motion_metrics(
        config=config.SerializeToString(),
        prediction_trajectory=tf.constant(g("prediction_trajectory"), tf.float32),
        prediction_score=tf.constant(g("prediction_score"), tf.float32),
        ground_truth_trajectory=tf.constant(g("ground_truth_trajectory"), tf.float32),
        ground_truth_is_valid=tf.constant(g("ground_truth_is_valid"), tf.bool),
        prediction_ground_truth_indices=tf.constant(
            g("prediction_ground_truth_indices"), tf.int64),
        prediction_ground_truth_indices_mask=tf.constant(
            g("prediction_ground_truth_indices_mask"), tf.bool),
        object_type=tf.constant(g("object_type"), tf.int64),
        object_id=tf.constant(g("object_id"), tf.int64),
        scenario_id=tf.constant([s.encode() for s in g("scenario_id").tolist()]))
    metrics = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP")
    res = {name: {m: float(np.asarray(out[j])[b]) for j, m in enumerate(metrics)}
           for b, name in enumerate(names)}
    results.append(res)
  with open(dst, "w") as f:
    json.dump(results, f)


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2])
