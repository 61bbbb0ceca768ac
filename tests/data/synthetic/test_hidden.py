"""Hidden-variable sidecars: aligned with the records, canonical names and answers only."""

import dataclasses
import json

import numpy as np
import pytest

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import config, hidden, scene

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


@pytest.mark.parametrize("knowledge", ["present", "future_oracle"])
def test_one_record_per_example_in_order_with_canonical_answers(synthetic_examples, knowledge):
  agents_key, scene_key = (("agents", "scene") if knowledge == "present" else
                           ("agents_future_oracle", "scene_future_oracle"))
  for f, rec in synthetic_examples:
    assert rec["scenario_id"].encode() == f["scenario/id"]
    assert set(rec[scene_key]) == set(hidden.SCENE_QUESTIONS)
    for q, a in rec[scene_key].items():
      assert a in ANSWERS[q], (q, a)
    current = f["state/current/valid"][:, 0] == 1
    slots = {int(s) for s in rec[agents_key]}
    assert slots == set(np.flatnonzero(current).tolist())  # every agent seen now, nothing else
    for slot, lab in rec[agents_key].items():
      cls = lab["class"]
      assert cls == CLASS_OF_TYPE[float(f["state/type"][int(slot)])]
      assert set(lab) == {"class", *QUESTIONS[cls]}
      for q in QUESTIONS[cls]:
        assert lab[q] in ANSWERS.get(q, YES_NO), (q, lab[q])


def _scenes_with_views(monkeypatch, count=6):
  """Generated scenes with the arguments of their `present_view` call."""
  calls = []
  original = hidden.present_view

  def spy(*args, **kwargs):
    calls.append((args, kwargs))
    return original(*args, **kwargs)

  monkeypatch.setattr(hidden, "present_view", spy)
  cfg = config.get_synthetic_config()
  scenes = list(scene.sample_scenarios(
      [(np.random.SeedSequence([3, i]), f"syn-{i}") for i in range(count)], cfg))
  return scenes, calls


def test_present_answers_read_nothing_after_the_current_step(monkeypatch):
  """Garbage in every simulated state after step 10 and in every hidden plan leaves the
  present answers as they are: they can only come from what a camera shows now."""
  scenes, calls = _scenes_with_views(monkeypatch)
  rng = np.random.default_rng(0)
  c = womd_spec.CURRENT_INDEX
  checked = 0
  for sc, (args, kwargs) in zip(scenes, calls):
    ro, spec, meta, m, sdc, occluded = args
    view = hidden.present_view(ro, spec, meta, m, sdc, occluded, **kwargs)
    future = {}
    for f in dataclasses.fields(ro):
      x = getattr(ro, f.name)
      if f.name == "blocked_by":  # [N,N]: who delayed whom over the whole run
        continue
      x = np.array(x, copy=True)
      axis = 0 if f.name == "light_states" else 1
      index = [slice(None)] * x.ndim
      index[axis] = slice(c + 1, None)
      x[tuple(index)] = rng.permutation(x[tuple(index)].ravel()).reshape(x[tuple(index)].shape)
      future[f.name] = x
    ro_garbage = dataclasses.replace(ro, **future)
    plans = {k: rng.uniform(0, 9, size=getattr(spec, k).shape)
             for k in ("slow_t", "slow_v", "brake_t", "t_go", "hold_s", "end_s", "sign_wait")}
    plans["brake_t"] = np.where(spec.brake_t <= c * 0.1, spec.brake_t, 2.0 + plans["brake_t"])
    spec_garbage = dataclasses.replace(spec, **plans)
    again = hidden.present_view(ro_garbage, spec_garbage, meta, m, sdc, occluded, **kwargs)
    assert hidden.present_agent_answers(again) == hidden.present_agent_answers(view)
    assert hidden.present_scene_answers(again) == hidden.present_scene_answers(view)
    checked += len(sc.hidden["agents"])
  assert checked > 20
  # The test can fail: the future oracle's labels do move with the future.
  ro, spec, meta, m, sdc, occluded = calls[0][0]
  moved = dataclasses.replace(ro, speed=np.where(np.arange(ro.speed.shape[1]) > c, 0.0,
                                                 ro.speed))
  assert (hidden.agent_labels(moved, spec, meta, m, sdc, occluded, **calls[0][1])
          != hidden.agent_labels(ro, spec, meta, m, sdc, occluded, **calls[0][1]))


def test_each_cue_precedes_its_behaviour(synthetic_examples):
  """The present answers carry the hidden plans through their cues: a YES is followed by the
  behaviour (the future oracle's answer) far more often than a NO."""
  pairs = {}
  for _, rec in synthetic_examples:
    for slot, lab in rec["agents"].items():
      truth = rec["agents_future_oracle"][slot]
      for q in ("slow_down", "stop", "cross", "keep_forward", "parked", "waiting"):
        if q in lab:
          pairs.setdefault((lab["class"], q), []).append((lab[q] == "YES", truth[q] == "YES"))
  for key in (("vehicle", "slow_down"), ("vehicle", "stop"), ("vehicle", "keep_forward"),
              ("vehicle", "parked"), ("pedestrian", "cross")):
    said, happened = np.array(pairs[key]).T
    assert said.sum() >= 3, key
    assert happened[said].mean() > happened[~said].mean() + 0.3, key


def test_future_oracle_answers_are_consistent_with_the_future(synthetic_examples):
  """A vehicle labelled stop=YES reaches ~0 speed within 3 s; keep_forward=YES keeps moving."""
  checked = 0
  for f, rec in synthetic_examples:
    speed = f["state/future/speed"][:, :30]
    valid = f["state/future/valid"][:, :30] == 1
    for slot, lab in rec["agents_future_oracle"].items():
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
