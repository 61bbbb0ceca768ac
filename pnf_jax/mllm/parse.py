"""Tolerant parsers from model text to vocabulary answers, with defect counts.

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

import collections
import dataclasses
import difflib
import functools
import json
import re
from typing import Any, Sequence

from pnf_jax.mllm import prompts, vocab

PARSER_VERSION = "pnf-parse-1"
Defects = collections.Counter

_GENERIC_ALIASES = {
    "TRUE": "YES", "Y": "YES", "YEP": "YES", "FALSE": "NO", "N": "NO",
    "UNKNOWN": vocab.UNSURE, "UNCERTAIN": vocab.UNSURE, "NOT SURE": vocab.UNSURE,
    "UNCLEAR": vocab.UNSURE, "N A": vocab.UNSURE, "NA": vocab.UNSURE, "NONE GIVEN": vocab.UNSURE,
    "CANNOT TELL": vocab.UNSURE, "CAN T TELL": vocab.UNSURE, "MAYBE": vocab.UNSURE,
}
_INDEX_HEADERS = {"agent", "agentid", "agentnumber", "id", "no", "number", "row", "index", "idx",
                  "vehicle", "vehicleid", "pedestrian", "pedestrianid", "object", "track", "",
                  "n", "num"}
_OPEN_TAG = re.compile(r"<\s*answers?\s*>", re.IGNORECASE)
_CLOSE_TAG = re.compile(r"<\s*[/\\]\s*answers?\s*>|<\s*answers?\s*/\s*>|\[\s*/\s*answers?\s*\]",
                        re.IGNORECASE)
_SEPARATOR_CELL = re.compile(r"^\s*:?-{2,}:?\s*$")
_FINAL_ANSWER = re.compile(r"final[\s_]*answers?\s*[:：=\-]*", re.IGNORECASE)
_TAG_TOKEN = re.compile(r"<\s*([^<>]*?)\s*>")


@dataclasses.dataclass
class VsaParse:
  """answers: one dict per agent in prompt order (question name -> answer); defects."""
  answers: list[dict[str, str]]
  defects: Defects

  def __post_init__(self):
    self.defects = +self.defects  # drop zero counts


@dataclasses.dataclass
class ScParse:
  answers: dict[str, str]
  defects: Defects

  def __post_init__(self):
    self.defects = +self.defects


def _norm_text(s: str) -> str:
  s = s.upper().replace("_", " ").replace("-", " ")
  s = re.sub(r"[^A-Z0-9 ]+", " ", s)
  return " ".join(s.split())


def _norm_header(s: str) -> str:
  return re.sub(r"[^a-z0-9]+", "", s.lower())


@functools.lru_cache(maxsize=None)
def _answer_table(set_name: str, question: str) -> tuple[tuple[str, ...], dict[str, str]]:
  q = vocab.question_set(set_name).question(question)
  table = {a: a for a in q.choices}
  for k, v in _GENERIC_ALIASES.items():
    if v in q.choices:
      table.setdefault(k, v)
  for k, v in q.answer_aliases:
    table[_norm_text(k)] = v
  return q.choices, table


@functools.lru_cache(maxsize=65536)
def canonical_answer(set_name: str, question: str, raw: str) -> tuple[str, str | None]:
  """(answer, defect or None) for one cell/token; never raises for any `raw` string."""
  choices, table = _answer_table(set_name, question)
  if raw in choices:
    return raw, None
  t = _norm_text(raw)
  if not t:
    return vocab.UNSURE, "missing_answer"
  if t in table:
    return table[t], "noncanonical_answer"
  # "YES (likely)", "NO - parked", "probably YES": exactly one vocabulary word in there.
  padded = f" {t} "
  found = {v for k, v in table.items() if f" {k} " in padded and len(k) > 1}
  if len(found) == 1:
    return found.pop(), "noncanonical_answer"
  return vocab.UNSURE, "unknown_answer"


@functools.lru_cache(maxsize=None)
def _header_map(set_name: str) -> dict[str, str]:
  out: dict[str, str] = {}
  for q in vocab.question_set(set_name).questions:
    for h in (q.header, q.name, q.text) + q.header_aliases:
      out.setdefault(_norm_header(h), q.name)
  return out


@functools.lru_cache(maxsize=4096)
def _match_header(set_name: str, cell: str) -> str | None:
  """Question name for a column header, "#" for an agent-number column, None if unknown."""
  key = _norm_header(cell)
  if key in _INDEX_HEADERS:
    return "#"
  hm = _header_map(set_name)
  if key in hm:
    return hm[key]
  close = difflib.get_close_matches(key, list(hm), n=1, cutoff=0.75)
  return hm[close[0]] if close else None


def _split_row(line: str) -> list[str]:
  s = line.strip()
  if s.startswith("|"):
    s = s[1:]
  if s.endswith("|"):
    s = s[:-1]
  return [c.strip() for c in s.split("|")]


def _tables(text: str) -> list[list[list[str]]]:
  """Markdown-ish tables: runs of lines with pipes, separator rows dropped."""
  tables, current = [], []
  for line in text.splitlines():
    s = line.strip()
    if "|" in s and (s.startswith("|") or s.count("|") >= 2):
      cells = _split_row(s)
      if cells and all(_SEPARATOR_CELL.match(c) or not c for c in cells):
        continue
      current.append(cells)
    elif current:
      tables.append(current)
      current = []
  if current:
    tables.append(current)
  return tables


def _answer_region(text: str, defects: Defects) -> tuple[str, bool]:
  """The text of the last <ANSWER> block (or the whole text) and whether tags were found."""
  opens = list(_OPEN_TAG.finditer(text))
  if not opens:
    if _CLOSE_TAG.search(text):
      defects["misspelled_tag"] += 1
      return text[:_CLOSE_TAG.search(text).start()], True
    defects["missing_answer_tags"] += 1
    return text, False
  if len(opens) > 1:
    defects["multiple_answer_blocks"] += 1
  # The last block that holds a table (a model may mention the tags in prose afterwards).
  blocks = []
  for m in opens:
    close = _CLOSE_TAG.search(text, m.end())
    blocks.append((m.end(), close))
  start, close = next(((b, c) for b, c in reversed(blocks)
                       if "|" in text[b:c.start() if c else len(text)]), blocks[-1])
  if close is None:
    defects["missing_close_tag"] += 1
    return text[start:], True
  if close.group(0).replace(" ", "").upper() != prompts.ANSWER_CLOSE:
    defects["misspelled_tag"] += 1
  return text[start:close.start()], True


def _is_int(s: str) -> int | None:
  m = re.fullmatch(r"\s*[#*]*\s*(?:[A-Za-z]+\s*)?(\d{1,4})\s*[.):*]*\s*", s)
  return int(m.group(1)) if m else None


def _table_score(set_name: str, table: list[list[str]]) -> tuple[int, bool]:
  """(score, has_header): header cells that name questions, else answer-like first-row cells."""
  head = table[0]
  named = sum(1 for c in head if _match_header(set_name, c) not in (None, "#"))
  if named:
    return 2 * named, True
  qs = vocab.question_set(set_name).questions
  cells = head[1:] if len(head) == len(qs) + 1 and _is_int(head[0]) is not None else head
  fits = sum(1 for q, c in zip(qs, cells)
             if canonical_answer(set_name, q.name, c)[1] in (None, "noncanonical_answer"))
  return (fits, False) if fits * 2 >= len(qs) else (0, False)


def parse_vsa_detailed(text: Any, agent_class: str, num_agents: int) -> VsaParse:
  """Parses a table-mode VSA answer; see the module docstring. Never raises on `text`."""
  qs = vocab.question_set(agent_class)
  defects: Defects = collections.Counter()
  answers = [qs.default_answers() for _ in range(max(num_agents, 0))]
  if not isinstance(text, str) or not text.strip():
    defects["empty_response"] += 1
    return VsaParse(answers, defects)
  try:
    _fill_vsa_from_table(text, agent_class, answers, defects)
  except Exception:  # A parser bug must not kill a job; counted so tests catch it.
    defects["parser_error"] += 1
    answers = [qs.default_answers() for _ in range(max(num_agents, 0))]
  return VsaParse(answers, defects)


def _fill_vsa_from_table(text: str, agent_class: str, answers: list[dict[str, str]],
                         defects: Defects) -> None:
  qs = vocab.question_set(agent_class)
  region, tagged = _answer_region(text, defects)
  tables = _tables(region)
  if not tables and tagged:
    tables = _tables(text)
    if tables:
      defects["table_outside_tags"] += 1
  scored = [(_table_score(agent_class, t), i) for i, t in enumerate(tables)]
  scored = [(s, i) for s, i in scored if s[0] > 0]
  if not scored:
    defects["no_table"] += 1
    return
  if len(scored) > 1:
    defects["multiple_tables"] += 1
  (score, has_header), best = max(scored, key=lambda x: (x[0][0], x[1]))
  table = tables[best]
  if has_header:
    columns = [_match_header(agent_class, c) for c in table[0]]
    rows = table[1:]
    seen: set[str] = set()
    for j, col in enumerate(columns):
      if col is None:
        defects["unknown_column"] += 1
      elif col != "#" and col in seen:
        defects["duplicate_column"] += 1
        columns[j] = None
      elif col is not None:
        seen.add(col)
    defects["missing_column"] += sum(1 for q in qs.names if q not in seen)
  else:
    defects["missing_header"] += 1
    rows = table
    columns = list(qs.names)
    if len(rows[0]) == len(columns) + 1 and _is_int(rows[0][0]) is not None:
      columns = ["#"] + columns
  index_col = columns.index("#") if "#" in columns else None
  _assign_rows(agent_class, rows, columns, index_col, answers, defects)


def _assign_rows(agent_class: str, rows: list[list[str]], columns: list[str | None],
                 index_col: int | None, answers: list[dict[str, str]], defects: Defects) -> None:
  n = len(answers)
  # Rows go by their agent number when every row has a distinct valid one, else by position.
  order = list(range(len(rows)))
  if index_col is not None:
    numbers = [_is_int(r[index_col]) if index_col < len(r) else None for r in rows]
    if all(k is not None and 1 <= k <= n for k in numbers) and len(set(numbers)) == len(numbers):
      order = [k - 1 for k in numbers]
    elif any(k is not None for k in numbers):
      defects["bad_agent_index"] += 1
  filled = set()
  for row, slot in zip(rows, order):
    if slot >= n:
      defects["extra_row"] += 1
      continue
    cols = columns
    if (index_col == 0 and len(row) == len(columns) - 1 and _is_int(row[0]) is None):
      cols = columns[1:]  # the row left out its agent number
      defects["missing_cell"] += 1
    if len(row) < len(cols):
      defects["missing_cell"] += len(cols) - len(row)
    elif len(row) > len(cols):
      defects["extra_cell"] += len(row) - len(cols)
    for col, cell in zip(cols, row):
      if col is None or col == "#":
        continue
      answer, defect = canonical_answer(agent_class, col, cell)
      answers[slot][col] = answer
      if defect:
        defects[defect] += 1
    filled.add(slot)
  defects["missing_row"] += n - len(filled)


def parse_vsa(text: Any, agent_class: str, num_agents: int) -> list[dict[str, str]]:
  """One dict per agent, in prompt order (question name -> vocabulary answer)."""
  return parse_vsa_detailed(text, agent_class, num_agents).answers


def _sc_tokens(rest: str) -> list[str]:
  if "<" in rest:
    return [t for t in _TAG_TOKEN.findall(rest) if "ANSWER" not in t.upper()]
  parts = [p for p in re.split(r"[,;|/]", rest) if p.strip()]
  if len(parts) > 1:
    return [p.strip() for p in parts]
  words = rest.replace("*", " ").split()
  out, i = [], 0
  while i < len(words):  # glue known two-word spellings ("SERVICE ROAD", "EXPRESS WAY")
    pair = " ".join(words[i:i + 2])
    if i + 1 < len(words) and any(
        _norm_text(pair) in _answer_table(vocab.SCENE.name, q)[1] for q in vocab.SCENE.names):
      out.append(pair)
      i += 2
    else:
      out.append(words[i])
      i += 1
  return out


def _align_sc_tokens(tokens: Sequence[str], answers: dict[str, str], defects: Defects) -> None:
  """Assigns tokens in question order, skipping questions a token cannot answer."""
  names = vocab.SCENE.names
  pointer = 0
  for token in tokens:
    if pointer >= len(names):
      defects["extra_token"] += 1
      continue
    hit = None
    for j in range(pointer, len(names)):
      answer, defect = canonical_answer(vocab.SCENE.name, names[j], token)
      if defect not in ("unknown_answer", "missing_answer"):
        if answer == vocab.UNSURE:  # UNSURE fits every question: it answers the next one.
          j = pointer
        hit = (j, answer, defect)
        break
    if hit is None:
      defects["unknown_answer"] += 1
      # With exactly one token per question keep the positions, else skip the token.
      if len(tokens) == len(names):
        pointer += 1
      continue
    j, answer, defect = hit
    if defect:
      defects[defect] += 1
    answers[names[j]] = answer
    pointer = j + 1
  defects["missing_token"] += max(0, len(names) - len(tokens))


def parse_sc_detailed(text: Any) -> ScParse:
  """Parses a table-mode SC answer (`Final answer: <A> <B> <C> <D>`). Never raises on `text`."""
  defects: Defects = collections.Counter()
  answers = vocab.SCENE.default_answers()
  if not isinstance(text, str) or not text.strip():
    defects["empty_response"] += 1
    return ScParse(answers, defects)
  try:
    _fill_sc(text, answers, defects)
  except Exception:  # counted; tests assert it never happens
    defects["parser_error"] += 1
    answers = vocab.SCENE.default_answers()
  return ScParse(answers, defects)


def _fill_sc(text: str, answers: dict[str, str], defects: Defects) -> None:
  clean = text.replace("*", "")
  matches = list(_FINAL_ANSWER.finditer(clean))
  if matches:
    rest = clean[matches[-1].end():]
    lines = [l for l in rest.splitlines() if l.strip()]
    line = lines[0] if lines else ""
    _align_sc_tokens(_sc_tokens(line), answers, defects)
    return
  defects["missing_final_answer"] += 1
  # Fallback: "Weather: rainy" style lines, the last one per question.
  for q in vocab.SCENE.questions:
    keys = "|".join(re.escape(h) for h in (q.header, q.name.replace("_", " ")) + q.header_aliases)
    found = re.findall(rf"(?:{keys})\s*[:=\-]\s*([^\n,;]+)", clean, re.IGNORECASE)
    if found:
      answer, defect = canonical_answer(vocab.SCENE.name, q.name, found[-1])
      answers[q.name] = answer
      if defect and defect != "noncanonical_answer":
        defects[defect] += 1


def parse_sc(text: Any) -> dict[str, str]:
  return parse_sc_detailed(text).answers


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
    name = _match_header(set_name, key)
    if name is None:
      defects["schema_violation"] += 1
    elif name != "#" and name not in seen:
      seen.add(name)
      answers[name] = _json_value(set_name, name, value, defects)
  defects["missing_column"] += sum(1 for q in answers if q not in seen)


def parse_vsa_json_detailed(text: Any, agent_class: str, num_agents: int) -> VsaParse:
  """Parses a JSON-mode VSA answer ({"reasoning", "agents": [...]}). Never raises on `text`."""
  qs = vocab.question_set(agent_class)
  defects: Defects = collections.Counter()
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
    numbers = [_is_int(str(it.get("agent", ""))) for it in dict_items]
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
  defects: Defects = collections.Counter()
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


def parse_response(kind: str, mode: str, text: Any, num_agents: int
                   ) -> tuple[list[dict[str, str]], Defects]:
  """Dispatch for the precompute: answers as a list (one dict for a scene) plus defects."""
  if kind == prompts.KIND_SCENE:
    p = parse_sc_json_detailed(text) if mode == prompts.MODE_JSON else parse_sc_detailed(text)
    return [p.answers], p.defects
  p = (parse_vsa_json_detailed(text, kind, num_agents) if mode == prompts.MODE_JSON
       else parse_vsa_detailed(text, kind, num_agents))
  return p.answers, p.defects
