"""Multi-hot encoding: one column per question plus the flag; never-asked rows stay zero."""

import numpy as np
import pytest

from pnf_jax.mllm import encode, vocab


def test_agent_round_trip_and_defaults():
  answers = {"signal": "BRAKE LIGHTS", "vehicle_type": "SUV", "slow_down": "YES"}
  row = encode.encode_agent("vehicle", answers)
  assert row.shape == (vocab.AGENT_MULTIHOT_DIM,)
  assert row.sum() == len(vocab.VEHICLE.questions) + 1  # one per question + the flag
  cls, decoded = encode.decode_agent(row)
  assert cls == "vehicle"
  assert decoded["signal"] == "BRAKE LIGHTS" and decoded["stop"] == "UNSURE"
  # The pedestrian block is untouched by a vehicle.
  ped = [i for i, c in enumerate(vocab.AGENT_COLUMNS) if c.set_name == "pedestrian"]
  assert row[ped].sum() == 0


def test_into_array_and_zero_rows():
  out = np.zeros((128, vocab.AGENT_MULTIHOT_DIM), np.float32)
  encode.encode_agents_into(out, [3, 7], "pedestrian", [{"cross": "YES"}, {}])
  assert out[3, vocab.agent_column("pedestrian", "cross", "YES")] == 1
  assert out[7, vocab.agent_column("pedestrian", "cross", "UNSURE")] == 1
  assert out.sum(axis=1)[[0, 1, 2, 4]].sum() == 0
  assert encode.decode_agent(out[0]) == (None, {})


def test_scene_and_bad_answers():
  row = encode.encode_scene({"weather": "RAINY", "time_of_day": "NIGHT"})
  assert row.sum() == 5 and row[vocab.scene_flag_column()] == 1
  assert encode.decode_scene(row)["road_type"] == "UNSURE"
  assert encode.decode_scene(np.zeros(vocab.SCENE_MULTIHOT_DIM)) == {}
  with pytest.raises(ValueError, match="not a vocabulary answer"):
    encode.encode_scene({"weather": "Rainy"})
