"""The MLLM question set: questions, allowed answers, ablation groups and the multi-hot layout.

This file is the one source of truth for what PnF asks an MLLM. The prompts, parsers, encoders,
the simulated backend, the sidecars and the model's ablation masks all derive from it, so
extending the question set (a new class, a new question) is a change here only.

Canonical names: questions are snake_case (`emergency_vehicle`, `walk_sidewalk`, ...); answers
are the upper-case vocabulary words with single spaces (`YES`, `TURN SIGNAL`, `SUV`, ...).
Every question defaults to `UNSURE`, also the two whose prompt lists no UNSURE (vehicle type,
time of day): an answer outside the vocabulary is recorded as UNSURE.

Multi-hot layout (`AGENT_COLUMNS`, `SCENE_COLUMNS`): for each question set in order, one column
per (question, answer) with UNSURE last, then one "annotated" flag column per set. A parsed
agent sets exactly one column per question of its class plus its class flag; an agent or scene
never asked is all zeros, so the model's learned gain sees a zero embedding for it.

Ablation groups (the paper's Table 4: signal, intention, type, scene) map to columns through
`agent_group_columns` / `scene_group_columns`. The paper names only four groups, so the
occlusion/visibility questions are filed under "type" (what the agent looks like) and
jaywalking under "intention" (what the pedestrian is doing next).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterable, Sequence

import numpy as np

UNSURE = "UNSURE"
YES, NO = "YES", "NO"
YES_NO_UNSURE = (YES, NO, UNSURE)

GROUP_SIGNAL = "signal"
GROUP_INTENTION = "intention"
GROUP_TYPE = "type"
GROUP_SCENE = "scene"
GROUPS = (GROUP_SIGNAL, GROUP_INTENTION, GROUP_TYPE, GROUP_SCENE)

# Bumped whenever the question set or the column layout changes (sidecars built with another
# version have other columns).
VOCAB_VERSION = "pnf-vocab-2"


@dataclasses.dataclass(frozen=True)
class Question:
  """One question of a prompt.

  Attributes:
    name: canonical snake_case name (parser output key, config value, sidecar column prefix).
    header: the answer-table column header the prompt asks for.
    text: the question as the prompt asks it, without the answer list.
    answers: the allowed answers in prompt order, as listed in the prompt.
    group: the ablation group (one of GROUPS).
    header_aliases: other column headers a model may write (compared after normalisation).
    answer_aliases: other spellings mapped to a canonical answer (after normalisation).
    time_varying: the true answer can change within seconds (signals, intentions, occlusion,
      an approaching intersection); what a delayed annotation (latency study) gets wrong.
  """
  name: str
  header: str
  text: str
  answers: tuple[str, ...]
  group: str
  header_aliases: tuple[str, ...] = ()
  answer_aliases: tuple[tuple[str, str], ...] = ()
  time_varying: bool = False

  @functools.cached_property
  def choices(self) -> tuple[str, ...]:
    """The encoded answers: the prompt's list with UNSURE last (added when not listed)."""
    return tuple(a for a in self.answers if a != UNSURE) + (UNSURE,)

  @property
  def lists_unsure(self) -> bool:
    return UNSURE in self.answers


@dataclasses.dataclass(frozen=True)
class QuestionSet:
  """The questions of one prompt kind ("vehicle", "pedestrian" or "scene"), in table order."""
  name: str
  questions: tuple[Question, ...]

  @property
  def names(self) -> tuple[str, ...]:
    return tuple(q.name for q in self.questions)

  def question(self, name: str) -> Question:
    for q in self.questions:
      if q.name == name:
        return q
    raise KeyError(f"question set {self.name!r} has no question {name!r}; "
                   f"known: {', '.join(self.names)}")

  def default_answers(self) -> dict[str, str]:
    return {q.name: UNSURE for q in self.questions}


def _yes_no(name: str, header: str, text: str, group: str, aliases: Sequence[str] = (),
            time_varying: bool = True) -> Question:
  return Question(name, header, text, YES_NO_UNSURE, group, tuple(aliases),
                  time_varying=time_varying)


_NEXT_3S = "In the next 3 seconds, will it"
VEHICLE = QuestionSet("vehicle", (
    _yes_no("emergency_vehicle", "Emergency Vehicle?",
            "Is the vehicle an emergency vehicle or first responder?", GROUP_TYPE,
            ("Emergency", "EV", "Emergency Vehicle", "First Responder"), time_varying=False),
    Question("vehicle_type", "Vehicle Type", "What type of vehicle is it?",
             ("SEDAN", "TRUCK", "BUS", "SUV", "OTHER"), GROUP_TYPE,
             ("Type", "Car Type", "Vehicle Class"),
             (("CAR", "SEDAN"), ("PICKUP", "TRUCK"), ("PICKUP TRUCK", "TRUCK"),
              ("LORRY", "TRUCK"), ("SPORT UTILITY VEHICLE", "SUV"), ("VAN", "OTHER"),
              ("MINIVAN", "OTHER"), ("COACH", "BUS"))),
    Question("signal", "Signal", "Which lights does it have on?",
             ("TURN SIGNAL", "BRAKE LIGHTS", "HAZARD LIGHTS", "NONE", UNSURE), GROUP_SIGNAL,
             ("Signals", "Lights", "Signal Lights"),
             (("TURN SIGNALS", "TURN SIGNAL"), ("BLINKER", "TURN SIGNAL"),
              ("INDICATOR", "TURN SIGNAL"), ("LEFT TURN SIGNAL", "TURN SIGNAL"),
              ("RIGHT TURN SIGNAL", "TURN SIGNAL"), ("BRAKE LIGHT", "BRAKE LIGHTS"),
              ("BRAKE", "BRAKE LIGHTS"), ("BRAKES", "BRAKE LIGHTS"),
              ("HAZARD LIGHT", "HAZARD LIGHTS"), ("HAZARDS", "HAZARD LIGHTS"),
              ("HAZARD", "HAZARD LIGHTS"), ("NO SIGNAL", "NONE"), ("OFF", "NONE")),
             time_varying=True),
    _yes_no("keep_forward", "Keep Forward", f"{_NEXT_3S} keep going forward?", GROUP_INTENTION,
            ("Forward", "Go Straight", "Keep Straight")),
    _yes_no("slow_down", "Slow Down", f"{_NEXT_3S} slow down?", GROUP_INTENTION,
            ("Slowing Down", "Decelerate")),
    _yes_no("turn", "Turn", f"{_NEXT_3S} turn?", GROUP_INTENTION, ("Turning",)),
    _yes_no("u_turn", "U-Turn", f"{_NEXT_3S} make a U-turn?", GROUP_INTENTION,
            ("UTurn", "U Turn")),
    _yes_no("parked", "Parked", f"{_NEXT_3S} stay parked?", GROUP_INTENTION, ("Park",)),
    _yes_no("stop", "Stop", f"{_NEXT_3S} stop?", GROUP_INTENTION, ("Stopping", "Stopped")),
    _yes_no("heavy_occlusion", "Heavy Occlusion",
            "Is the vehicle heavily occluded by a stationary object?", GROUP_TYPE,
            ("Occlusion", "Occluded", "Heavily Occluded")),
))

_NEXT_3S_PED = "In the next 3 seconds, will they"
PEDESTRIAN = QuestionSet("pedestrian", (
    _yes_no("jaywalking", "Jay Walking?", "Is the pedestrian jaywalking?", GROUP_INTENTION,
            ("Jaywalking", "Jaywalk", "Jay Walk")),
    _yes_no("micromobility", "Micromobility",
            "Is the pedestrian on a micromobility vehicle, such as a scooter or skateboard?",
            GROUP_TYPE, ("Micro Mobility", "Scooter"), time_varying=False),
    _yes_no("walk_sidewalk", "Walk on Sidewalk", f"{_NEXT_3S_PED} walk on the sidewalk?",
            GROUP_INTENTION, ("Walk Sidewalk", "Sidewalk", "Walking on Sidewalk")),
    _yes_no("cross", "Cross", f"{_NEXT_3S_PED} cross the road?", GROUP_INTENTION,
            ("Crossing",)),
    _yes_no("turn", "Turn", f"{_NEXT_3S_PED} turn?", GROUP_INTENTION, ("Turning",)),
    _yes_no("stop", "Stop", f"{_NEXT_3S_PED} stop?", GROUP_INTENTION, ("Stopping",)),
    _yes_no("waiting", "Waiting", f"{_NEXT_3S_PED} wait where they are?", GROUP_INTENTION,
            ("Wait",)),
    _yes_no("low_visibility", "Low Visibility",
            "Is the pedestrian occluded or hard to see?", GROUP_TYPE,
            ("Visibility", "Occluded", "Occlusion", "Not Visible")),
))

# Cyclists: the vehicle intentions that a bicycle has, plus the pedestrian visibility question
# (a rider is as easily hidden as a walker). Not in the paper, whose VSA asks vehicles and
# pedestrians only; `mllm.agent_classes` selects the paper's two.
_NEXT_3S_CYC = "In the next 3 seconds, will the cyclist"
CYCLIST = QuestionSet("cyclist", (
    _yes_no("keep_forward", "Keep Forward", f"{_NEXT_3S_CYC} keep going forward?",
            GROUP_INTENTION, ("Forward", "Go Straight", "Keep Straight")),
    _yes_no("slow_down", "Slow Down", f"{_NEXT_3S_CYC} slow down?", GROUP_INTENTION,
            ("Slowing Down", "Decelerate")),
    _yes_no("turn", "Turn", f"{_NEXT_3S_CYC} turn?", GROUP_INTENTION, ("Turning",)),
    _yes_no("u_turn", "U-Turn", f"{_NEXT_3S_CYC} make a U-turn?", GROUP_INTENTION,
            ("UTurn", "U Turn")),
    _yes_no("stop", "Stop", f"{_NEXT_3S_CYC} stop?", GROUP_INTENTION, ("Stopping", "Stopped")),
    _yes_no("low_visibility", "Low Visibility", "Is the cyclist occluded or hard to see?",
            GROUP_TYPE, ("Visibility", "Occluded", "Occlusion", "Not Visible")),
))

SCENE = QuestionSet("scene", (
    Question("weather", "Weather", "What is the weather condition?",
             ("SUNNY", "RAINY", "SNOWY", "FOGGY", "DARK", UNSURE), GROUP_SCENE, (),
             (("CLEAR", "SUNNY"), ("SUN", "SUNNY"), ("RAIN", "RAINY"), ("SNOW", "SNOWY"),
              ("FOG", "FOGGY"))),
    Question("time_of_day", "Time of Day", "What is the time of day?",
             ("DAY", "EVENING", "NIGHT"), GROUP_SCENE, ("Time",),
             (("DAYTIME", "DAY"), ("DAY TIME", "DAY"), ("NIGHTTIME", "NIGHT"),
              ("NIGHT TIME", "NIGHT"), ("DUSK", "EVENING"))),
    Question("road_type", "Road Type", "What type of road are you on?",
             ("RESIDENTIAL", "HIGHWAY", "EXPRESS", "SERVICE", "OTHER", UNSURE), GROUP_SCENE,
             ("Road",),
             (("EXPRESS WAY", "EXPRESS"), ("EXPRESSWAY", "EXPRESS"),
              ("SERVICE ROAD", "SERVICE"), ("FREEWAY", "HIGHWAY"))),
    _yes_no("intersection", "Intersection",
            "Are you approaching an intersection or lane merge?", GROUP_SCENE,
            ("Approaching Intersection", "Lane Merge")),
))

# The agent classes that can be asked, in multi-hot block order; WOMD state/type -> class.
# The layout always holds every class (a run that asks fewer leaves their blocks zero), so
# sidecars of the paper's two-class prompts and of all three share one D_a.
AGENT_QUESTION_SETS = (VEHICLE, PEDESTRIAN, CYCLIST)
AGENT_CLASSES = tuple(s.name for s in AGENT_QUESTION_SETS)
PAPER_AGENT_CLASSES = ("vehicle", "pedestrian")
WOMD_TYPE_TO_CLASS = {1: "vehicle", 2: "pedestrian", 3: "cyclist"}  # "other" (4) is not asked.
ANNOTATED = "annotated"


def check_agent_classes(classes) -> tuple[str, ...]:
  """The asked classes as a tuple in layout order; unknown names are an error."""
  if isinstance(classes, str):
    classes = [c.strip() for c in classes.split(",") if c.strip()]
  unknown = [c for c in classes if c not in AGENT_CLASSES]
  if unknown or not classes:
    raise ValueError(f"mllm.agent_classes must name some of {', '.join(AGENT_CLASSES)}; got "
                     f"{list(classes)!r}")
  return tuple(c for c in AGENT_CLASSES if c in classes)


def question_set(agent_class_or_scene: str) -> QuestionSet:
  for s in AGENT_QUESTION_SETS + (SCENE,):
    if s.name == agent_class_or_scene:
      return s
  raise KeyError(f"unknown question set {agent_class_or_scene!r}; known: "
                 f"{', '.join(AGENT_CLASSES + (SCENE.name,))}")


@dataclasses.dataclass(frozen=True)
class Column:
  """One multi-hot column: `set_name/question=ANSWER`, or a set's `set_name/annotated` flag."""
  set_name: str
  question: str  # ANNOTATED for a flag column
  answer: str  # "" for a flag column
  group: str  # "" for a flag column

  @property
  def label(self) -> str:
    if self.question == ANNOTATED:
      return f"{self.set_name}/{ANNOTATED}"
    return f"{self.set_name}/{self.question}={self.answer}"


def _columns(sets: Sequence[QuestionSet]) -> tuple[Column, ...]:
  cols = [Column(s.name, q.name, a, q.group) for s in sets for q in s.questions for a in q.choices]
  cols += [Column(s.name, ANNOTATED, "", "") for s in sets]
  return tuple(cols)


AGENT_COLUMNS = _columns(AGENT_QUESTION_SETS)
SCENE_COLUMNS = _columns((SCENE,))
AGENT_MULTIHOT_DIM = len(AGENT_COLUMNS)  # D_a, flags included
SCENE_MULTIHOT_DIM = len(SCENE_COLUMNS)  # D_s, flag included
MULTIHOT_DIMS = (AGENT_MULTIHOT_DIM, SCENE_MULTIHOT_DIM)  # (D_a, D_s), as a BatchLayout takes them


# The most columns one row sets: an agent of the class with the most questions (one answer
# each, plus its flag), a scene (its answers plus the flag). The PnF embeddings are initialised
# by these, not by D_a / D_s, so adding a class does not shrink the others' embeddings.
ACTIVE_AGENT_COLUMNS = max(len(s.questions) + 1 for s in AGENT_QUESTION_SETS)
ACTIVE_SCENE_COLUMNS = len(SCENE.questions) + 1


def multihot_dims(pnf_enabled: bool) -> tuple[int, int]:
  """The (D_a, D_s) of a run's batches: the vocabulary's with PnF, none without."""
  return MULTIHOT_DIMS if pnf_enabled else (0, 0)

_AGENT_INDEX = {(c.set_name, c.question, c.answer): i for i, c in enumerate(AGENT_COLUMNS)}
_SCENE_INDEX = {(c.set_name, c.question, c.answer): i for i, c in enumerate(SCENE_COLUMNS)}


def agent_column(agent_class: str, question: str, answer: str) -> int:
  """Column of (class, question, answer) in the agent multi-hot."""
  try:
    return _AGENT_INDEX[(agent_class, question, answer)]
  except KeyError:
    raise KeyError(f"no agent column for {agent_class}/{question}={answer}") from None


def scene_column(question: str, answer: str) -> int:
  try:
    return _SCENE_INDEX[(SCENE.name, question, answer)]
  except KeyError:
    raise KeyError(f"no scene column for {question}={answer}") from None


def agent_flag_column(agent_class: str) -> int:
  """The "annotated" flag column of an agent class."""
  return agent_column(agent_class, ANNOTATED, "")


def scene_flag_column() -> int:
  return scene_column(ANNOTATED, "")


def _check_group(group: str) -> None:
  if group not in GROUPS:
    raise ValueError(f"unknown MLLM feature group {group!r}; known: {', '.join(GROUPS)}")


def agent_group_columns(group: str) -> list[int]:
  """Agent multi-hot columns of the questions in `group` (flags excluded); [] for "scene"."""
  _check_group(group)
  return [i for i, c in enumerate(AGENT_COLUMNS) if c.group == group]


def scene_group_columns(group: str) -> list[int]:
  """Scene multi-hot columns of the questions in `group` (flag excluded)."""
  _check_group(group)
  return [i for i, c in enumerate(SCENE_COLUMNS) if c.group == group]


def _kept_columns(columns: Sequence[Column], groups: Iterable[str]) -> list[int]:
  groups = set(groups)
  for g in groups:
    _check_group(g)
  kept_sets = {c.set_name for c in columns if c.group in groups}
  # A set's flag is kept when any of its questions is kept, so "annotated" still marks the
  # rows that carry information; with no kept question the whole row is zero.
  return [i for i, c in enumerate(columns)
          if c.group in groups or (c.question == ANNOTATED and c.set_name in kept_sets)]


def agent_columns_for_groups(groups: Iterable[str]) -> list[int]:
  """Agent columns kept by an ablation that uses `groups` (their questions plus class flags)."""
  return _kept_columns(AGENT_COLUMNS, groups)


def scene_columns_for_groups(groups: Iterable[str]) -> list[int]:
  return _kept_columns(SCENE_COLUMNS, groups)


def agent_group_mask(groups: Iterable[str]) -> np.ndarray:
  """[D_a] float32 mask, 1 on the columns kept by `groups` (multiply the multi-hot by it)."""
  mask = np.zeros(AGENT_MULTIHOT_DIM, np.float32)
  mask[agent_columns_for_groups(groups)] = 1.0
  return mask


def scene_group_mask(groups: Iterable[str]) -> np.ndarray:
  """[D_s] float32 mask, 1 on the columns kept by `groups`."""
  mask = np.zeros(SCENE_MULTIHOT_DIM, np.float32)
  mask[scene_columns_for_groups(groups)] = 1.0
  return mask


def column_masks(groups: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
  """(agent mask [D_a], scene mask [D_s]) of the columns an ablation with `groups` keeps: what
  the model's PnF fusion multiplies the multi-hots by (it never reads this vocabulary)."""
  groups = tuple(groups)
  return agent_group_mask(groups), scene_group_mask(groups)
