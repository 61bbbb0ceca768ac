"""Prompt builders for the Visual Semantic Analyzer (per agent class) and the Scene Categorizer.

The wording is ours; the questions and their answer lists come from `vocab`, in the paper's
structure: a role, the questions with their allowed answers, a worked example with an
explanation and an answer, "default to UNSURE unless certain", and the answer last.

Two output modes:
  MODE_TABLE: the paper's chain of thought, then a markdown table wrapped in <ANSWER> tags
    (VSA), or a `Final answer: <A> <B> <C> <D>` line (SC). Parsed by `parse.parse_vsa/parse_sc`.
  MODE_JSON: a JSON object following `vsa_schema` / `sc_schema` (string enums, a free-text
    `reasoning` field first so the model still reasons before answering), for backends with
    structured output. Parsed by `parse.parse_vsa_json/parse_sc_json`.

`PROMPT_VERSION` enters the cache key: change it whenever the rendered text changes.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Sequence

from pnf_jax.mllm import vocab

PROMPT_VERSION = "pnf-prompts-2"
MODE_TABLE = "table"
MODE_JSON = "json"
MODES = (MODE_TABLE, MODE_JSON)
KIND_SCENE = vocab.SCENE.name  # request kinds: "vehicle", "pedestrian", "scene"
ANSWER_OPEN, ANSWER_CLOSE = "<ANSWER>", "</ANSWER>"
AGENT_INDEX_HEADER = "Agent"

_NOUNS = {"vehicle": ("vehicle", "vehicles"), "pedestrian": ("pedestrian", "pedestrians"),
          "cyclist": ("cyclist", "cyclists")}

# Worked examples (two agents each), answers given in question order.
_VSA_EXAMPLES = {
    "vehicle": (
        ("SUV (row 1)", "It is approaching the intersection with its brake lights on, so it "
         "will most likely slow down; a turn or a stop are possible but not certain."),
        ("SEDAN (row 2)", "Nothing suggests a lane change or a signal; it is centred in its "
         "lane and will most likely keep going forward."),
        (("NO", "SUV", "BRAKE LIGHTS", "NO", "YES", "UNSURE", "NO", "NO", "UNSURE", "NO"),
         ("NO", "SEDAN", "NONE", "YES", "UNSURE", "UNSURE", "NO", "NO", "NO", "NO")),
    ),
    "pedestrian": (
        ("Pedestrian on a scooter (row 1)", "They ride an electric scooter across the "
         "crosswalk of the intersection; crossing there is legal, so not jaywalking, and they "
         "will keep crossing."),
        ("Pedestrian on the sidewalk (row 2)", "They walk along the sidewalk towards the "
         "corner and will probably turn there."),
        (("NO", "YES", "NO", "YES", "NO", "NO", "NO", "NO"),
         ("NO", "NO", "YES", "NO", "YES", "NO", "NO", "NO")),
    ),
    "cyclist": (
        ("Cyclist in the bike lane (row 1)", "They ride steadily in the bike lane and look "
         "straight ahead, so they will most likely keep going forward."),
        ("Cyclist at the junction (row 2)", "They stop pedalling and look over the left "
         "shoulder before the junction: slowing down, a left turn is possible."),
        (("YES", "NO", "NO", "NO", "NO", "NO"),
         ("UNSURE", "YES", "UNSURE", "NO", "NO", "NO")),
    ),
}


@dataclasses.dataclass(frozen=True)
class RenderedPrompt:
  """A prompt ready for a backend.

  Attributes:
    kind: "vehicle", "pedestrian" (VSA) or "scene" (SC).
    mode: MODE_TABLE or MODE_JSON.
    text: the full prompt text.
    schema: the JSON schema (MODE_JSON), else None.
    num_agents: agents asked about (VSA; 0 for the SC).
    version: PROMPT_VERSION.
  """
  kind: str
  mode: str
  text: str
  schema: dict[str, Any] | None
  num_agents: int
  version: str = PROMPT_VERSION


def _choices_text(q: vocab.Question) -> str:
  return ", ".join(f"<{a}>" for a in q.answers)


def _check_mode(mode: str) -> None:
  if mode not in MODES:
    raise ValueError(f"unknown prompt mode {mode!r}; known: {', '.join(MODES)}")


def vsa_schema(agent_class: str) -> dict[str, Any]:
  """Strict JSON schema of a VSA answer: reasoning first, then one object per agent."""
  qs = vocab.question_set(agent_class)
  item_props: dict[str, Any] = {"agent": {"type": "integer",
                                          "description": "the agent's number in the list"}}
  for q in qs.questions:
    item_props[q.name] = {"type": "string", "enum": list(q.choices), "description": q.text}
  return {
      "type": "object",
      "properties": {
          "reasoning": {"type": "string", "description": "explanation, written first"},
          "agents": {"type": "array", "items": {
              "type": "object", "properties": item_props, "required": list(item_props),
              "additionalProperties": False}},
      },
      "required": ["reasoning", "agents"],
      "additionalProperties": False,
  }


def sc_schema() -> dict[str, Any]:
  """Strict JSON schema of an SC answer."""
  props: dict[str, Any] = {"reasoning": {"type": "string",
                                         "description": "explanation, written first"}}
  for q in vocab.SCENE.questions:
    props[q.name] = {"type": "string", "enum": list(q.choices), "description": q.text}
  return {"type": "object", "properties": props, "required": list(props),
          "additionalProperties": False}


def table_header(agent_class: str, with_index: bool = True) -> str:
  qs = vocab.question_set(agent_class)
  cells = ([AGENT_INDEX_HEADER] if with_index else []) + [q.header for q in qs.questions]
  return "| " + " | ".join(cells) + " |\n|" + "---|" * len(cells)


def table_row(answers: Sequence[str], index: int | None = None) -> str:
  cells = ([str(index)] if index is not None else []) + list(answers)
  return "| " + " | ".join(cells) + " |"


def render_vsa(agent_class: str, agent_notes: Sequence[str], mode: str = MODE_TABLE,
               images_description: str = "") -> RenderedPrompt:
  """The VSA prompt for `len(agent_notes)` agents of one class, in the given order.

  Args:
    agent_notes: one short locating description per agent (e.g. "12 m ahead, 3 m left"),
      in the order the answers must follow; agent i of the list is number i in the images.
    images_description: what the request's images are, in order (the image source's words;
      "" for a text-only request).
  """
  _check_mode(mode)
  qs = vocab.question_set(agent_class)
  one, many = _NOUNS[agent_class]
  n = len(agent_notes)
  lines = [
      "You are the perception system of a self-driving car. "
      + (f"For each of the {n} {many} listed below" if n != 1 else f"For the {one} listed below")
      + ", tell me what it is, what it shows and how it will move in the next 3 seconds.",
      "",
      f"The {many}, in this order (answer for each one, in the same order; positions are "
      "relative to your car):",
  ]
  lines += [f"{i + 1}. {one} {i + 1}: {note}" for i, note in enumerate(agent_notes)]
  if images_description:
    lines += ["", f"Images: {images_description} Agent number i in the images is {one} i of "
              "the list."]
  lines += ["", "Questions:"]
  lines += [f"- {q.header} — {q.text} Select from: {_choices_text(q)}." for q in qs.questions]
  title_a, why_a, title_b, why_b, rows = _example(agent_class)
  lines += ["", "Example, for two " + many + ":", "**Explanation of certain predictions:**",
            f"* **{title_a}:** {why_a}", f"* **{title_b}:** {why_b}"]
  if mode == MODE_TABLE:
    lines += [ANSWER_OPEN, table_header(agent_class)]
    lines += [table_row(r, i + 1) for i, r in enumerate(rows)]
    lines += [ANSWER_CLOSE, ""]
    closing = (f"Explain first, then output the table of answers last, one row per {one} "
               f"({n} row{'s' if n != 1 else ''}), wrapped in {ANSWER_OPEN} and {ANSWER_CLOSE} tags.")
  else:
    example = {"reasoning": f"{title_a}: {why_a} {title_b}: {why_b}",
               "agents": [{"agent": i + 1, **dict(zip(qs.names, r))} for i, r in enumerate(rows)]}
    lines += ["Answer:", json.dumps(example), ""]
    closing = (f"Answer with one JSON object: the reasoning first, then `agents`, one object "
               f"per {one} ({n} objects) in the order above.")
  lines += [f"Default to <{vocab.UNSURE}> unless you are certain; answer <{vocab.UNSURE}> if "
            "you cannot see clearly.", closing]
  schema = vsa_schema(agent_class) if mode == MODE_JSON else None
  return RenderedPrompt(agent_class, mode, "\n".join(lines), schema, n)


def _example(agent_class: str):
  (title_a, why_a), (title_b, why_b), rows = _VSA_EXAMPLES[agent_class]
  return title_a, why_a, title_b, why_b, rows


def render_sc(mode: str = MODE_TABLE, images_description: str = "") -> RenderedPrompt:
  """The SC prompt (one per scene); `images_description` says what its images are."""
  _check_mode(mode)
  qs = vocab.SCENE.questions
  lines = [
      "You are a self-driving car. Describe the driving scene: the weather, the time of day, the type of road, whether "
      "you are approaching an intersection or a lane merge, and how the scene may evolve in "
      "the next 3 seconds (which actors matter).",
      "",
      "Questions:",
  ]
  lines += [f"- {q.text} Select from: {_choices_text(q)}." for q in qs]
  example_logic = ("Logic: The road ahead is empty apart from a fallen branch. The road is wet "
                   "and drops hit the windshield, so it is raining. It is light outside, so it "
                   "is day time. Houses line both sides, so this is a residential road. No "
                   "intersection or merge is ahead.")
  example = ("RAINY", "DAY", "RESIDENTIAL", "NO")
  lines += ["", "Example:"]
  if mode == MODE_TABLE:
    lines += [example_logic, "Final answer: " + " ".join(f"<{a}>" for a in example), ""]
    closing = ("Reason first, starting with `Logic:`, then end with one line `Final answer:` "
               "followed by the four answers in the order of the questions, each in <> brackets.")
  else:
    lines += [json.dumps({"reasoning": example_logic[len("Logic: "):],
                          **dict(zip(vocab.SCENE.names, example))}), ""]
    closing = "Answer with one JSON object: the reasoning first, then the four answers."
  if images_description:
    lines += [f"Now look at this scene. Images: {images_description}"]
  lines += [f"Default to <{vocab.UNSURE}> unless you are certain.", closing]
  schema = sc_schema() if mode == MODE_JSON else None
  return RenderedPrompt(KIND_SCENE, mode, "\n".join(lines), schema, 0)
