"""The table format (the paper's): chain-of-thought, then an <ANSWER> table (VSA) or a
final-answer line (SC), parsed tolerantly; see `pnf_jax.mllm.parse` for the defect names."""

from __future__ import annotations

import re
from typing import Any, Sequence

from pnf_jax.mllm import prompts, vocab
from pnf_jax.mllm.parse.common import (Defects, ScParse, VsaParse, answer_table, canonical_answer,
                                       is_int, match_header, norm_text)

_OPEN_TAG = re.compile(r"<\s*answers?\s*>", re.IGNORECASE)
_CLOSE_TAG = re.compile(r"<\s*[/\\]\s*answers?\s*>|<\s*answers?\s*/\s*>|\[\s*/\s*answers?\s*\]",
                        re.IGNORECASE)
_SEPARATOR_CELL = re.compile(r"^\s*:?-{2,}:?\s*$")
_FINAL_ANSWER = re.compile(r"final[\s_]*answers?\s*[:：=\-]*", re.IGNORECASE)
_TAG_TOKEN = re.compile(r"<\s*([^<>]*?)\s*>")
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


def _table_score(set_name: str, table: list[list[str]]) -> tuple[int, bool]:
  """(score, has_header): header cells that name questions, else answer-like first-row cells."""
  head = table[0]
  named = sum(1 for c in head if match_header(set_name, c) not in (None, "#"))
  if named:
    return 2 * named, True
  qs = vocab.question_set(set_name).questions
  cells = head[1:] if len(head) == len(qs) + 1 and is_int(head[0]) is not None else head
  fits = sum(1 for q, c in zip(qs, cells)
             if canonical_answer(set_name, q.name, c)[1] in (None, "noncanonical_answer"))
  return (fits, False) if fits * 2 >= len(qs) else (0, False)


def parse_vsa_detailed(text: Any, agent_class: str, num_agents: int) -> VsaParse:
  """Parses a table-mode VSA answer; see the module docstring. Never raises on `text`."""
  qs = vocab.question_set(agent_class)
  defects: Defects = Defects()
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
    columns = [match_header(agent_class, c) for c in table[0]]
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
    if len(rows[0]) == len(columns) + 1 and is_int(rows[0][0]) is not None:
      columns = ["#"] + columns
  index_col = columns.index("#") if "#" in columns else None
  _assign_rows(agent_class, rows, columns, index_col, answers, defects)


def _assign_rows(agent_class: str, rows: list[list[str]], columns: list[str | None],
                 index_col: int | None, answers: list[dict[str, str]], defects: Defects) -> None:
  n = len(answers)
  # Rows go by their agent number when every row has a distinct valid one, else by position.
  order = list(range(len(rows)))
  if index_col is not None:
    numbers = [is_int(r[index_col]) if index_col < len(r) else None for r in rows]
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
    if (index_col == 0 and len(row) == len(columns) - 1 and is_int(row[0]) is None):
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
        norm_text(pair) in answer_table(vocab.SCENE.name, q)[1] for q in vocab.SCENE.names):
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
  defects: Defects = Defects()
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
