"""Hidden-variable sidecars: aligned with the records, canonical names and answers only."""

import json

import numpy as np
import pytest

from pnf_jax.data.synthetic import hidden

YES_NO = {"YES", "NO"}
ANSWERS = {
    "emergency_vehicle": YES_NO, "vehicle_type": {"SEDAN", "SUV", "TRUCK", "BUS", "OTHER"},
    "signal": {"TURN SIGNAL", "BRAKE LIGHTS", "HAZARD LIGHTS", "NONE"},
    "weather": {"SUNNY", "RAINY", "SNOWY", "FOGGY", "DARK"}, "time_of_day": {"DAY", "EVENING", "NIGHT"},
    "road_type": {"RESIDENTIAL", "HIGHWAY", "EXPRESS", "SERVICE", "OTHER"}, "intersection": YES_NO,
}
CLASS_OF_TYPE = {1.0: "vehicle", 2.0: "pedestrian", 3.0: "cyclist"}
QUESTIONS = {"vehicle": hidden.VEHICLE_QUESTIONS, "pedestrian": hidden.PEDESTRIAN_QUESTIONS,
             "cyclist": hidden.CYCLIST_QUESTIONS}


def test_one_record_per_example_in_order_with_canonical_answers(synthetic_examples):
  for f, rec in synthetic_examples:
    assert rec["scenario_id"].encode() == f["scenario/id"]
    assert set(rec["scene"]) == set(hidden.SCENE_QUESTIONS)
    for q, a in rec["scene"].items():
      assert a in ANSWERS[q], (q, a)
    current = f["state/current/valid"][:, 0] == 1
    slots = {int(s) for s in rec["agents"]}
    assert slots == set(np.flatnonzero(current).tolist())  # every agent seen now, nothing else
    for slot, lab in rec["agents"].items():
      cls = lab["class"]
      assert cls == CLASS_OF_TYPE[float(f["state/type"][int(slot)])]
      assert set(lab) == {"class", *QUESTIONS[cls]}
      for q in QUESTIONS[cls]:
        assert lab[q] in ANSWERS.get(q, YES_NO), (q, lab[q])


def test_hidden_answers_are_consistent_with_the_future(synthetic_examples):
  """A vehicle labelled stop=YES reaches ~0 speed within 3 s; keep_forward=YES keeps moving."""
  checked = 0
  for f, rec in synthetic_examples:
    speed = f["state/future/speed"][:, :30]
    valid = f["state/future/valid"][:, :30] == 1
    for slot, lab in rec["agents"].items():
      a = int(slot)
      if lab["class"] != "vehicle" or not valid[a].all():
        continue
      if lab["stop"] == "YES":
        assert speed[a].min() < 0.5
      if lab["keep_forward"] == "YES":
        assert speed[a].mean() > 1.0
      checked += 1
  assert checked > 50


def test_read_hidden_errors_name_the_file(tmp_path):
  shard = tmp_path / "train.tfrecord-00000-of-00001"
  with pytest.raises(FileNotFoundError, match="hidden.jsonl"):
    hidden.read_hidden(str(shard))
  (tmp_path / "train.tfrecord-00000-of-00001.hidden.jsonl").write_text(
      json.dumps({"scenario_id": "syn-a", "scene": {}, "agents": {}}) + "\n{not json\n")
  with pytest.raises(ValueError, match="line 2"):
    hidden.read_hidden(str(shard))
  # The sidecar path itself is accepted too.
  (tmp_path / "b.hidden.jsonl").write_text(json.dumps({"scenario_id": "syn-b", "scene": {}, "agents": {}}))
  assert hidden.read_hidden(str(tmp_path / "b.hidden.jsonl"))[0]["scenario_id"] == "syn-b"
