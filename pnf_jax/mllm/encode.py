"""Answers -> multi-hot vectors in the `vocab` layout (and back, for inspection and tests).

An annotated agent row has one 1 per question of its class (UNSURE included) plus its class's
"annotated" flag; a scene row likewise plus the scene flag. Rows never asked stay all zeros.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from pnf_jax.mllm import vocab


def _agent_columns(agent_class: str, answers: Mapping[str, str]) -> list[int]:
  qs = vocab.question_set(agent_class)
  cols = [vocab.agent_flag_column(agent_class)]
  for q in qs.questions:
    answer = answers.get(q.name, vocab.UNSURE)
    try:
      cols.append(vocab.agent_column(agent_class, q.name, answer))
    except KeyError:
      raise ValueError(f"{agent_class}/{q.name}: {answer!r} is not a vocabulary answer "
                       f"({', '.join(q.choices)}); parse model text with pnf_jax.mllm.parse "
                       "first") from None
  return cols


def encode_agent(agent_class: str, answers: Mapping[str, str]) -> np.ndarray:
  """[D_a] float32 multi-hot of one agent's answers (missing questions count as UNSURE)."""
  row = np.zeros(vocab.AGENT_MULTIHOT_DIM, np.float32)
  row[_agent_columns(agent_class, answers)] = 1.0
  return row


def encode_agents_into(out: np.ndarray, slots: Sequence[int], agent_class: str,
                       answers: Sequence[Mapping[str, str]]) -> None:
  """Writes the rows of `answers` into `out[slots]` ([128, D_a] per scenario), in place."""
  if len(slots) != len(answers):
    raise ValueError(f"{len(slots)} slots but {len(answers)} answer dicts")
  for slot, a in zip(slots, answers):
    out[slot] = 0.0
    out[slot, _agent_columns(agent_class, a)] = 1.0


def encode_scene(answers: Mapping[str, str]) -> np.ndarray:
  """[D_s] float32 multi-hot of a scene's answers."""
  row = np.zeros(vocab.SCENE_MULTIHOT_DIM, np.float32)
  cols = [vocab.scene_flag_column()]
  for q in vocab.SCENE.questions:
    answer = answers.get(q.name, vocab.UNSURE)
    try:
      cols.append(vocab.scene_column(q.name, answer))
    except KeyError:
      raise ValueError(f"scene/{q.name}: {answer!r} is not a vocabulary answer "
                       f"({', '.join(q.choices)})") from None
  row[cols] = 1.0
  return row


def decode_agent(row: np.ndarray) -> tuple[str | None, dict[str, str]]:
  """(agent class, answers) of a multi-hot row; (None, {}) for a row never asked."""
  on = np.flatnonzero(np.asarray(row) > 0.5)
  cols = [vocab.AGENT_COLUMNS[i] for i in on]
  classes = [c.set_name for c in cols if c.question == vocab.ANNOTATED]
  if not classes:
    return None, {}
  return classes[0], {c.question: c.answer for c in cols
                      if c.set_name == classes[0] and c.question != vocab.ANNOTATED}


def decode_scene(row: np.ndarray) -> dict[str, str]:
  """Scene answers of a multi-hot row; {} for a scene never asked."""
  on = np.flatnonzero(np.asarray(row) > 0.5)
  cols = [vocab.SCENE_COLUMNS[i] for i in on]
  if not any(c.question == vocab.ANNOTATED for c in cols):
    return {}
  return {c.question: c.answer for c in cols if c.question != vocab.ANNOTATED}
