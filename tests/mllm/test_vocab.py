"""The vocabulary's layout: the contract the sidecars, the model masks and the parsers share."""

import pytest

from pnf_jax.mllm import vocab


def test_dimensions_and_unsure_default():
  assert vocab.AGENT_MULTIHOT_DIM == len(vocab.AGENT_COLUMNS) == 80  # 30 + 24 + 19 + 3 flags
  assert vocab.SCENE_MULTIHOT_DIM == len(vocab.SCENE_COLUMNS) == 20
  for s in vocab.AGENT_QUESTION_SETS + (vocab.SCENE,):
    for q in s.questions:
      assert q.choices[-1] == vocab.UNSURE
      assert len(set(q.choices)) == len(q.choices)
  assert "UNSURE" in vocab.VEHICLE.question("vehicle_type").choices
  assert not vocab.VEHICLE.question("vehicle_type").lists_unsure


def test_canonical_names_of_the_issue():
  assert vocab.VEHICLE.names == ("emergency_vehicle", "vehicle_type", "signal", "keep_forward",
                                 "slow_down", "turn", "u_turn", "parked", "stop",
                                 "heavy_occlusion")
  assert vocab.PEDESTRIAN.names == ("jaywalking", "micromobility", "walk_sidewalk", "cross",
                                    "turn", "stop", "waiting", "low_visibility")
  assert vocab.CYCLIST.names == ("keep_forward", "slow_down", "turn", "u_turn", "stop",
                                 "low_visibility")
  assert vocab.SCENE.names == ("weather", "time_of_day", "road_type", "intersection")


def test_agent_classes_setting():
  assert vocab.check_agent_classes("cyclist, vehicle") == ("vehicle", "cyclist")
  assert vocab.check_agent_classes(vocab.PAPER_AGENT_CLASSES) == ("vehicle", "pedestrian")
  assert vocab.WOMD_TYPE_TO_CLASS[3] == "cyclist"
  with pytest.raises(ValueError, match="agent_classes"):
    vocab.check_agent_classes("vehicle,truck")
  with pytest.raises(ValueError, match="agent_classes"):
    vocab.check_agent_classes("")


def test_groups_partition_the_answer_columns():
  agent = [i for g in vocab.GROUPS for i in vocab.agent_group_columns(g)]
  scene = [i for g in vocab.GROUPS for i in vocab.scene_group_columns(g)]
  flags_a = {vocab.agent_flag_column(c) for c in vocab.AGENT_CLASSES}
  assert sorted(agent + list(flags_a)) == list(range(vocab.AGENT_MULTIHOT_DIM))
  assert sorted(scene + [vocab.scene_flag_column()]) == list(range(vocab.SCENE_MULTIHOT_DIM))
  assert vocab.agent_group_columns("scene") == []
  assert vocab.scene_group_columns("signal") == []
  signal = vocab.agent_group_columns("signal")
  assert [vocab.AGENT_COLUMNS[i].answer for i in signal] == [
      "TURN SIGNAL", "BRAKE LIGHTS", "HAZARD LIGHTS", "NONE", "UNSURE"]


def test_masks_keep_flags_only_with_a_question():
  full = vocab.agent_group_mask(vocab.GROUPS)
  assert full.sum() == vocab.AGENT_MULTIHOT_DIM
  assert vocab.agent_group_mask(["scene"]).sum() == 0
  signal = vocab.agent_group_mask(["signal"])  # vehicle only: the pedestrian flag is off
  assert signal[vocab.agent_flag_column("vehicle")] == 1
  assert signal[vocab.agent_flag_column("pedestrian")] == 0
  assert vocab.scene_group_mask(["scene"]).sum() == vocab.SCENE_MULTIHOT_DIM
  assert vocab.scene_group_mask(["type"]).sum() == 0
  with pytest.raises(ValueError, match="unknown MLLM feature group"):
    vocab.agent_group_columns("signals")


def test_column_lookup():
  i = vocab.agent_column("pedestrian", "cross", "YES")
  assert vocab.AGENT_COLUMNS[i].label == "pedestrian/cross=YES"
  assert vocab.agent_column("vehicle", "turn", "YES") != vocab.agent_column("pedestrian", "turn", "YES")
  with pytest.raises(KeyError):
    vocab.scene_column("weather", "CLOUDY")
