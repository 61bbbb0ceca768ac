"""Parsers: a corpus of realistic bad outputs, defect counts, and property-based fuzzing."""

import json

import hypothesis
from hypothesis import strategies as st
import pytest

from pnf_jax.mllm import parse, prompts, vocab

HEADER = ("| Emergency Vehicle? | Vehicle Type | Signal | Keep Forward | Slow Down | Turn | U-Turn |"
          " Parked | Stop | Heavy Occlusion |\n|---|---|---|---|---|---|---|---|---|---|")
ROW1 = "| NO | SUV | BRAKE LIGHTS | NO | YES | UNSURE | NO | NO | UNSURE | NO |"
ROW2 = "| NO | SEDAN | NONE | YES | UNSURE | UNSURE | NO | NO | NO | NO |"
A1 = dict(zip(vocab.VEHICLE.names, ("NO", "SUV", "BRAKE LIGHTS", "NO", "YES", "UNSURE", "NO",
                                    "NO", "UNSURE", "NO")))
A2 = dict(zip(vocab.VEHICLE.names, ("NO", "SEDAN", "NONE", "YES", "UNSURE", "UNSURE", "NO", "NO",
                                    "NO", "NO")))
UNSURE_V = vocab.VEHICLE.default_answers()
PAPER = f"**Explanation:**\n* **SUV (first row):** brakes.\n<ANSWER>\n{HEADER}\n{ROW1}\n{ROW2}\n<\\ANSWER>"


# (name, text, expected answers, defects that must be counted)
VSA_CORPUS = [
    ("paper_output_misspelled_close_tag", PAPER, [A1, A2], {"misspelled_tag"}),
    ("no_tags", f"Reasoning.\n\n{HEADER}\n{ROW1}\n{ROW2}\n", [A1, A2], {"missing_answer_tags"}),
    ("missing_close_tag", f"<ANSWER>\n{HEADER}\n{ROW1}\n{ROW2}", [A1, A2], {"missing_close_tag"}),
    ("lowercase_tags_and_prose_after",
     f"<answer>\n{HEADER}\n{ROW1}\n{ROW2}\n</answer>\nHope this helps!", [A1, A2], set()),
    ("casing_and_punctuation",
     f"<ANSWER>\n{HEADER}\n| no | Suv | <BRAKE LIGHTS> | No. | yes | unsure | NO | no | Unsure | N |"
     f"\n{ROW2}\n</ANSWER>", [A1, A2], {"noncanonical_answer"}),
    ("underscores_and_synonyms",
     f"<ANSWER>\n{HEADER}\n| NO | SUV | BRAKE_LIGHTS | NO | YES | UNSURE | NO | NO | UNSURE | NO |\n"
     "| FALSE | Car | none | yes (likely) | not sure | ? | NO | NO | NO | NO |\n</ANSWER>",
     [A1, A2], {"noncanonical_answer"}),
    ("answer_outside_vocabulary",
     f"<ANSWER>\n{HEADER}\n| NO | CONVERTIBLE | BLINKING | NO | YES | UNSURE | NO | NO | UNSURE | NO |"
     f"\n</ANSWER>", [dict(A1, vehicle_type="UNSURE", signal="UNSURE")], {"unknown_answer"}),
    ("missing_cells",
     f"<ANSWER>\n{HEADER}\n| NO | SUV | BRAKE LIGHTS | NO | YES |\n{ROW2}\n</ANSWER>",
     [dict(UNSURE_V, emergency_vehicle="NO", vehicle_type="SUV", signal="BRAKE LIGHTS",
           keep_forward="NO", slow_down="YES"), A2], {"missing_cell"}),
    ("extra_cells", f"<ANSWER>\n{HEADER}\n{ROW1} maybe |\n{ROW2}\n</ANSWER>", [A1, A2],
     {"extra_cell"}),
    ("fewer_rows", f"<ANSWER>\n{HEADER}\n{ROW1}\n</ANSWER>", [A1, UNSURE_V], {"missing_row"}),
    ("more_rows", f"<ANSWER>\n{HEADER}\n{ROW1}\n{ROW2}\n{ROW2}\n</ANSWER>", [A1, A2], {"extra_row"}),
    ("reordered_renamed_columns",
     "<ANSWER>\n| Vehicle Type | Emergency | Signals | Stop | Slow Down | Keep Forward | Turn | "
     "U Turn | Parked | Occlusion |\n|---|---|---|---|---|---|---|---|---|---|\n"
     "| SUV | NO | BRAKE LIGHTS | UNSURE | YES | NO | UNSURE | NO | NO | NO |\n</ANSWER>", [A1],
     set()),
    ("agent_number_column_out_of_order",
     f"<ANSWER>\n| Agent {HEADER.splitlines()[0]}\n|---{HEADER.splitlines()[1]}\n"
     f"| 2 {ROW2}\n| 1 {ROW1}\n</ANSWER>", [A1, A2], set()),
    ("misspelled_header", f"<ANSWER>\n{HEADER.replace('Heavy Occlusion', 'Heavy Ocluson')}\n{ROW1}\n</ANSWER>",
     [A1], set()),
    ("unknown_extra_column",
     f"<ANSWER>\n{HEADER.splitlines()[0]} Confidence |\n{HEADER.splitlines()[1]}---|\n"
     f"{ROW1} 0.9 |\n</ANSWER>", [A1], {"unknown_column"}),
    ("several_tables_take_answer_table",
     "| Agent | Explanation |\n|---|---|\n| 1 | brakes on |\n\n<ANSWER>\n" + f"{HEADER}\n{ROW1}\n</ANSWER>",
     [A1], set()),
    ("echoed_example_then_answer",
     f"<ANSWER>\n{HEADER}\n{ROW2}\n</ANSWER>\nActually:\n<ANSWER>\n{HEADER}\n{ROW1}\n</ANSWER>",
     [A1], {"multiple_answer_blocks"}),
    ("headerless_table", f"<ANSWER>\n{ROW1}\n{ROW2}\n</ANSWER>", [A1, A2], {"missing_header"}),
    ("no_table_at_all", "I cannot see any vehicles clearly in these images.", [UNSURE_V],
     {"no_table"}),
    ("empty", "", [UNSURE_V], {"empty_response"}),
    ("truncated_mid_row", f"<ANSWER>\n{HEADER}\n{ROW1}\n| NO | SED", [A1, dict(
        UNSURE_V, emergency_vehicle="NO")],
     {"missing_close_tag", "missing_cell"}),
]


@pytest.mark.parametrize("name,text,expected,defects", VSA_CORPUS, ids=[c[0] for c in VSA_CORPUS])
def test_vsa_corpus(name, text, expected, defects):
  got = parse.parse_vsa_detailed(text, "vehicle", len(expected))
  assert got.answers == expected, name
  assert defects <= set(got.defects), (name, got.defects)
  assert "parser_error" not in got.defects


def test_clean_answer_has_no_defects_and_paper_pedestrian():
  text = (f"<ANSWER>\n{HEADER}\n{ROW1}\n{ROW2}\n</ANSWER>")
  assert parse.parse_vsa_detailed(text, "vehicle", 2).defects == {}
  ped = ("* **Pedestrian on Scooter (first row):** crossing legally.\n<ANSWER>\n"
         "| Jay Walking? | Micromobility | Walk on Sidewalk | Cross | Turn | Stop | Waiting | "
         "Low Visibility |\n|---|---|---|---|---|---|---|---|\n"
         "| NO | YES | NO | YES | NO | NO | NO | NO |\n<\\ANSWER>")
  (a,) = parse.parse_vsa(ped, "pedestrian", 1)
  assert a["micromobility"] == "YES" and a["cross"] == "YES" and a["jaywalking"] == "NO"


SC_CORPUS = [
    ("paper", "Logic: streetlights.\n\nFinal answer: <DARK> <NIGHT> <RESIDENTIAL> <YES>",
     ("DARK", "NIGHT", "RESIDENTIAL", "YES"), set()),
    ("missing_token", "Final answer: <NIGHT> <RESIDENTIAL> <YES>",
     ("UNSURE", "NIGHT", "RESIDENTIAL", "YES"), {"missing_token"}),
    ("extra_token", "Final answer: <RAINY> <DAY> <CAREFUL> <SERVICE> <NO> <OK>",
     ("RAINY", "DAY", "SERVICE", "NO"), {"unknown_answer"}),
    ("plain_words_bold", "**Final Answer:** Rainy, daytime, service road, no",
     ("RAINY", "DAY", "SERVICE", "NO"), {"noncanonical_answer"}),
    ("space_separated_two_word", "final answer: sunny day express way yes",
     ("SUNNY", "DAY", "EXPRESS", "YES"), set()),
    ("next_line", "Final answer:\n<FOGGY> <EVENING> <HIGHWAY> <UNSURE>",
     ("FOGGY", "EVENING", "HIGHWAY", "UNSURE"), set()),
    ("unknown_word_keeps_positions", "Final answer: <CLOUDY> <DAY> <RESIDENTIAL> <NO>",
     ("UNSURE", "DAY", "RESIDENTIAL", "NO"), {"unknown_answer"}),
    ("key_value_fallback", "Weather: Snowy\nTime of day: night\nRoad type: highway\n",
     ("SNOWY", "NIGHT", "HIGHWAY", "UNSURE"), {"missing_final_answer"}),
    ("last_final_answer_wins", "Final answer: <SUNNY> <DAY> <OTHER> <NO>\nCorrection:\n"
     "Final answer: <RAINY> <DAY> <OTHER> <NO>", ("RAINY", "DAY", "OTHER", "NO"), set()),
    ("nothing", "The image is too blurry.", ("UNSURE",) * 4, {"missing_final_answer"}),
]


@pytest.mark.parametrize("name,text,expected,defects", SC_CORPUS, ids=[c[0] for c in SC_CORPUS])
def test_sc_corpus(name, text, expected, defects):
  got = parse.parse_sc_detailed(text)
  assert tuple(got.answers[q] for q in vocab.SCENE.names) == expected, (name, got)
  assert defects <= set(got.defects), (name, got.defects)


def test_json_modes():
  good = json.dumps({"reasoning": "x", "agents": [
      {"agent": 2, **A2}, {"agent": 1, **A1}]})
  assert parse.parse_vsa_json(good, "vehicle", 2) == [A1, A2]
  assert parse.parse_vsa_json_detailed(good, "vehicle", 2).defects == {}
  fenced = "Here you go:\n```json\n" + good + "\n```\nDone."
  assert parse.parse_vsa_json(fenced, "vehicle", 2) == [A1, A2]
  truncated = good[:len(good) // 2 + 40]
  got = parse.parse_vsa_json_detailed(truncated, "vehicle", 2)
  assert got.answers[1]["vehicle_type"] == "SEDAN" and "repaired_json" in got.defects
  bad = parse.parse_vsa_json_detailed("{not json", "vehicle", 1)
  assert bad.answers == [UNSURE_V] and "invalid_json" in bad.defects
  sc = parse.parse_sc_json_detailed('{"reasoning": "r", "weather": "rainy", "time_of_day": "NIGHT",'
                                    ' "road_type": "MOON", "intersection": true}')
  assert sc.answers == {"weather": "RAINY", "time_of_day": "NIGHT", "road_type": "UNSURE",
                        "intersection": "YES"}
  assert {"unknown_answer", "noncanonical_answer"} <= set(sc.defects)


def test_prompt_examples_parse_back():
  for cls in vocab.AGENT_CLASSES:
    text = prompts.render_vsa(cls, ["a", "b"]).text
    start = text.index(prompts.ANSWER_OPEN)
    example = text[start:text.index(prompts.ANSWER_CLOSE) + len(prompts.ANSWER_CLOSE)]
    got = parse.parse_vsa_detailed(example, cls, 2)
    assert got.defects == {} and got.answers[0] != got.answers[1]
    # The closing instruction mentions the tags again: the table block still wins.
    assert parse.parse_vsa(text[start:], cls, 2) == got.answers


def _vocab_only(answers, qs):
  for a in answers:
    assert set(a) == set(qs.names)
    for q in qs.questions:
      assert a[q.name] in q.choices


_WORDS = st.sampled_from(["|", "<ANSWER>", "</ANSWER>", "<\\ANSWER>", "\n", "---", "YES", "no",
                          "Final answer:", "<", ">", "{", "}", "[", "]", '"agents":', ":", ",",
                          "BRAKE_LIGHTS", "Signal", "Agent", "1", "99", "-3", "```json", '"',
                          "Emergency Vehicle?", "SUNNY", "<DAY>", "\\", "\x00", "é", " "])
_TEXT = st.one_of(st.text(max_size=300), st.lists(_WORDS, max_size=80).map("".join))


@hypothesis.settings(max_examples=300, deadline=None, database=None)
@hypothesis.given(text=_TEXT, n=st.integers(0, 9), cls=st.sampled_from(vocab.AGENT_CLASSES))
def test_fuzz_vsa_never_raises(text, n, cls):
  for p in (parse.parse_vsa_detailed, parse.parse_vsa_json_detailed):
    got = p(text, cls, n)
    assert len(got.answers) == n
    _vocab_only(got.answers, vocab.question_set(cls))
    assert "parser_error" not in got.defects
    assert all(v > 0 for v in got.defects.values())


@hypothesis.settings(max_examples=300, deadline=None, database=None)
@hypothesis.given(text=_TEXT)
def test_fuzz_sc_never_raises(text):
  for p in (parse.parse_sc_detailed, parse.parse_sc_json_detailed):
    got = p(text)
    _vocab_only([got.answers], vocab.SCENE)
    assert "parser_error" not in got.defects


def test_non_string_inputs():
  assert parse.parse_vsa(None, "vehicle", 1) == [UNSURE_V]
  assert parse.parse_sc(b"bytes")["weather"] == "UNSURE"
