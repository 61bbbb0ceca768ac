"""Prompts ask every question with its vocabulary; JSON schemas are strict and portable."""

import pytest

from pnf_jax.mllm import prompts, vocab


@pytest.mark.parametrize("cls", vocab.AGENT_CLASSES)
def test_vsa_prompt_content(cls):
  p = prompts.render_vsa(cls, ["10 m ahead", "3 m behind", "far left"])
  assert p.num_agents == 3 and p.schema is None and p.version == prompts.PROMPT_VERSION
  for q in vocab.question_set(cls).questions:
    assert q.header in p.text
    assert ", ".join(f"<{a}>" for a in q.answers) in p.text
  assert "1. " in p.text and "3. " in p.text and "3 rows" in p.text
  assert "UNSURE" in p.text.split("Example")[-1]  # the default instruction comes last
  assert p.text.rstrip().endswith("tags.")
  assert prompts.render_vsa(cls, ["x"]).text != prompts.render_vsa(cls, ["y"]).text


def _strict(schema):
  if schema.get("type") == "object":
    assert schema["additionalProperties"] is False
    assert schema["required"] == list(schema["properties"])
    for v in schema["properties"].values():
      _strict(v)
  if schema.get("type") == "array":
    _strict(schema["items"])
  allowed = {"type", "properties", "required", "additionalProperties", "enum", "items",
             "description"}
  assert set(schema) <= allowed


def test_json_mode_schemas():
  for cls in vocab.AGENT_CLASSES:
    p = prompts.render_vsa(cls, ["a"], prompts.MODE_JSON)
    _strict(p.schema)
    assert list(p.schema["properties"]) == ["reasoning", "agents"]  # reasoning first
    item = p.schema["properties"]["agents"]["items"]["properties"]
    assert item[vocab.question_set(cls).questions[-1].name]["enum"][-1] == "UNSURE"
    assert "<ANSWER>" not in p.text
  sc = prompts.render_sc(prompts.MODE_JSON)
  _strict(sc.schema)
  assert sc.schema["properties"]["time_of_day"]["enum"] == ["DAY", "EVENING", "NIGHT", "UNSURE"]


def test_sc_prompt_and_modes():
  p = prompts.render_sc()
  assert "Final answer:" in p.text and p.kind == "scene"
  for q in vocab.SCENE.questions:
    assert ", ".join(f"<{a}>" for a in q.answers) in p.text
  with pytest.raises(ValueError, match="unknown prompt mode"):
    prompts.render_sc("xml")
