"""The JSON format: a JSON object per the prompts' schema, in a code fence or truncated too;
see `pnf_jax.mllm.parse` for the defect names."""

from __future__ import annotations

import json
import re
from typing import Any

from pnf_jax.mllm import vocab
from pnf_jax.mllm.parse.common import (Defects, ScParse, VsaParse, canonical_answer, is_int,
                                       match_header)


def _close_truncated_json(s: str) -> str | None:
  """Closes the strings/brackets a truncated JSON text left open (best effort)."""
  stack, in_str, esc = [], False, False
  for ch in s:
    if in_str:
      if esc:
        esc = False
      elif ch == "\\":
        esc = True
      elif ch == '"':
        in_str = False
    elif ch == '"':
      in_str = True
    elif ch in "{[":
      stack.append("}" if ch == "{" else "]")
    elif ch in "}]":
      if not stack:
        return None
      stack.pop()
  if not stack and not in_str:
    return None
  out = s + ('"' if in_str else "")
  out = re.sub(r'(,\s*"[^"]*"\s*:?\s*|,\s*|:\s*)$', "", out.rstrip())
  return out + "".join(reversed(stack))


def _load_json(text: str, defects: Defects) -> Any:
  s = text.strip()
  fence = re.search(r"```(?:json|JSON)?\s*(.*?)(?:```|$)", s, re.DOTALL)
  if fence and not s.startswith(("{", "[")):
    s = fence.group(1).strip()
  starts = [i for i in (s.find("{"), s.find("[")) if i >= 0]
  if not starts:
    defects["invalid_json"] += 1
    return None
  s = s[min(starts):]
  try:
    return json.JSONDecoder().raw_decode(s)[0]
  except (json.JSONDecodeError, RecursionError):
    pass
  repaired = _close_truncated_json(s)
  if repaired is not None:
    try:
      value = json.loads(repaired)
      defects["repaired_json"] += 1
      return value
    except (json.JSONDecodeError, RecursionError):
      pass
  defects["invalid_json"] += 1
  return None


def _json_value(set_name: str, question: str, value: Any, defects: Defects) -> str:
  if isinstance(value, bool):
    value = "YES" if value else "NO"
  if not isinstance(value, str):
    defects["schema_violation"] += 1
    return vocab.UNSURE
  answer, defect = canonical_answer(set_name, question, value)
  if defect:
    defects[defect] += 1
  return answer


def _fill_from_object(set_name: str, obj: dict, answers: dict[str, str],
                      defects: Defects) -> None:
  seen = set()
  for key, value in obj.items():
    if not isinstance(key, str) or key.lower() in ("reasoning", "explanation", "logic"):
      continue
    name = match_header(set_name, key)
    if name is None:
      defects["schema_violation"] += 1
    elif name != "#" and name not in seen:
      seen.add(name)
      answers[name] = _json_value(set_name, name, value, defects)
  defects["missing_column"] += sum(1 for q in answers if q not in seen)


def parse_vsa_json_detailed(text: Any, agent_class: str, num_agents: int) -> VsaParse:
  """Parses a JSON-mode VSA answer ({"reasoning", "agents": [...]}). Never raises on `text`."""
  qs = vocab.question_set(agent_class)
  defects: Defects = Defects()
  answers = [qs.default_answers() for _ in range(max(num_agents, 0))]
  if not isinstance(text, str) or not text.strip():
    defects["empty_response"] += 1
    return VsaParse(answers, defects)
  try:
    value = _load_json(text, defects)
    items = None
    if isinstance(value, list):
      items = value
      defects["schema_violation"] += 1
    elif isinstance(value, dict):
      items = value.get("agents")
      if not isinstance(items, list):
        lists = [v for v in value.values() if isinstance(v, list)]
        items = lists[0] if len(lists) == 1 else None
        defects["schema_violation"] += 1
    if items is None:
      if value is not None:
        defects["schema_violation"] += 1
      defects["missing_row"] += len(answers)
      return VsaParse(answers, defects)
    dict_items = [it for it in items if isinstance(it, dict)]
    defects["schema_violation"] += len(items) - len(dict_items)
    numbers = [is_int(str(it.get("agent", ""))) for it in dict_items]
    n = len(answers)
    if all(k is not None and 1 <= k <= n for k in numbers) and len(set(numbers)) == len(numbers):
      order = [k - 1 for k in numbers]
    else:
      order = list(range(len(dict_items)))
      if any(k is not None for k in numbers):
        defects["bad_agent_index"] += 1
    filled = set()
    for it, slot in zip(dict_items, order):
      if slot >= n:
        defects["extra_row"] += 1
        continue
      _fill_from_object(agent_class, it, answers[slot], defects)
      filled.add(slot)
    defects["missing_row"] += n - len(filled)
  except Exception:  # counted; tests assert it never happens
    defects["parser_error"] += 1
    answers = [qs.default_answers() for _ in range(max(num_agents, 0))]
  return VsaParse(answers, defects)


def parse_vsa_json(text: Any, agent_class: str, num_agents: int) -> list[dict[str, str]]:
  return parse_vsa_json_detailed(text, agent_class, num_agents).answers


def parse_sc_json_detailed(text: Any) -> ScParse:
  """Parses a JSON-mode SC answer. Never raises on `text`."""
  defects: Defects = Defects()
  answers = vocab.SCENE.default_answers()
  if not isinstance(text, str) or not text.strip():
    defects["empty_response"] += 1
    return ScParse(answers, defects)
  try:
    value = _load_json(text, defects)
    if isinstance(value, dict):
      _fill_from_object(vocab.SCENE.name, value, answers, defects)
    elif value is not None:
      defects["schema_violation"] += 1
  except Exception:  # counted; tests assert it never happens
    defects["parser_error"] += 1
    answers = vocab.SCENE.default_answers()
  return ScParse(answers, defects)


def parse_sc_json(text: Any) -> dict[str, str]:
  return parse_sc_json_detailed(text).answers
