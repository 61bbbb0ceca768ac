"""Tolerant parsers from model text to vocabulary answers, with defect counts.

  common.py     answer and header normalisation, the result types
  table.py      the table format (chain-of-thought, then an <ANSWER> table or final answer)
  json_mode.py  the JSON format

What real models do and what these parsers accept: missing or misspelled tags (`<\\ANSWER>`),
prose around and between tables, several tables (the one whose header matches the questions
best wins, the last on a tie), rows with missing or extra cells, `Yes` / `<YES>` / `yes.` /
`BRAKE_LIGHTS` / synonyms, reordered or renamed columns, an agent-number column, fewer or more
rows than agents, a final-answer line with missing or extra tokens, JSON in code fences,
truncated JSON. Whatever does not fit the vocabulary becomes UNSURE. No function here raises on
model output; each returns its answers plus a Counter of defects (names below), so a run can
report how clean its answers were.

Defect names: empty_response, missing_answer_tags, misspelled_tag, missing_close_tag,
table_outside_tags, multiple_answer_blocks, multiple_tables, no_table, missing_header,
unknown_column, duplicate_column, missing_column, missing_cell, extra_cell, missing_row,
extra_row, bad_agent_index, missing_answer, noncanonical_answer, unknown_answer,
missing_final_answer, missing_token, extra_token, invalid_json, repaired_json,
schema_violation, parser_error (a bug here; tests assert it never happens).
"""

from __future__ import annotations

from typing import Any

from pnf_jax.mllm import prompts
from pnf_jax.mllm.parse.common import Defects, ScParse, VsaParse, canonical_answer
from pnf_jax.mllm.parse.json_mode import (parse_sc_json, parse_sc_json_detailed, parse_vsa_json,
                                          parse_vsa_json_detailed)
from pnf_jax.mllm.parse.table import parse_sc, parse_sc_detailed, parse_vsa, parse_vsa_detailed

PARSER_VERSION = "pnf-parse-1"


def parse_response(kind: str, mode: str, text: Any, num_agents: int
                   ) -> tuple[list[dict[str, str]], Defects]:
  """Dispatch for the precompute: answers as a list (one dict for a scene) plus defects."""
  if kind == prompts.KIND_SCENE:
    p = parse_sc_json_detailed(text) if mode == prompts.MODE_JSON else parse_sc_detailed(text)
    return [p.answers], p.defects
  p = (parse_vsa_json_detailed(text, kind, num_agents) if mode == prompts.MODE_JSON
       else parse_vsa_detailed(text, kind, num_agents))
  return p.answers, p.defects
