"""What both answer formats share: answer and header normalisation, the result types."""

from __future__ import annotations

import collections
import dataclasses
import difflib
import functools
import re

from pnf_jax.mllm import vocab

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


def norm_text(s: str) -> str:
  s = s.upper().replace("_", " ").replace("-", " ")
  s = re.sub(r"[^A-Z0-9 ]+", " ", s)
  return " ".join(s.split())


def norm_header(s: str) -> str:
  return re.sub(r"[^a-z0-9]+", "", s.lower())


@functools.lru_cache(maxsize=None)
def answer_table(set_name: str, question: str) -> tuple[tuple[str, ...], dict[str, str]]:
  q = vocab.question_set(set_name).question(question)
  table = {a: a for a in q.choices}
  for k, v in _GENERIC_ALIASES.items():
    if v in q.choices:
      table.setdefault(k, v)
  for k, v in q.answer_aliases:
    table[norm_text(k)] = v
  return q.choices, table


@functools.lru_cache(maxsize=65536)
def canonical_answer(set_name: str, question: str, raw: str) -> tuple[str, str | None]:
  """(answer, defect or None) for one cell/token; never raises for any `raw` string."""
  choices, table = answer_table(set_name, question)
  if raw in choices:
    return raw, None
  t = norm_text(raw)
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
def header_map(set_name: str) -> dict[str, str]:
  out: dict[str, str] = {}
  for q in vocab.question_set(set_name).questions:
    for h in (q.header, q.name, q.text) + q.header_aliases:
      out.setdefault(norm_header(h), q.name)
  return out


@functools.lru_cache(maxsize=4096)
def match_header(set_name: str, cell: str) -> str | None:
  """Question name for a column header, "#" for an agent-number column, None if unknown."""
  key = norm_header(cell)
  if key in _INDEX_HEADERS:
    return "#"
  hm = header_map(set_name)
  if key in hm:
    return hm[key]
  close = difflib.get_close_matches(key, list(hm), n=1, cutoff=0.75)
  return hm[close[0]] if close else None


def is_int(s: str) -> int | None:
  m = re.fullmatch(r"\s*[#*]*\s*(?:[A-Za-z]+\s*)?(\d{1,4})\s*[.):*]*\s*", s)
  return int(m.group(1)) if m else None
