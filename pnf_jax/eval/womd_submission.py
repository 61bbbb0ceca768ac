"""The WOMD motion-prediction challenge submission: predictions -> `MotionChallengeSubmission`.

The message types are the challenge's (package `waymo.open_dataset`, the official field
numbers of waymo-open-dataset's `protos/motion_submission.proto`), built here from a
descriptor at import time in a private descriptor pool: no protoc step, and no clash with
waymo-open-dataset's own classes when both are loaded. Their bytes are the official ones.

A submission holds, per scenario of the split, each `tracks_to_predict` object's (`state/id`)
up to 6 scored trajectories of 16 points: 2 Hz from 1.5 s to 8 s, the scenario's steps 15, 20,
..., 90 (future indices 4, 9, ..., 79 of a WOMD record). `write_archive` shards it and packs the
tar.gz the server accepts; `validate` checks it against the split's objects and the header
fields the server requires.
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
import tarfile
from typing import Mapping, Sequence

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

# The 16 submitted points: future steps 4, 9, ..., 79 (scenario steps 15, 20, ..., 90).
SUBMISSION_STEPS = np.arange(4, 80, 5)
MAX_TRAJECTORIES = 6
SHARD_NAME = "motion_submission.binproto-{:05d}-of-{:05d}"
_PACKAGE = "waymo.open_dataset"
_F = descriptor_pb2.FieldDescriptorProto

# (message, [(field, number, type, label, message type or enum)]), the official numbering.
_MESSAGES = (
    ("Trajectory", [("center_x", 2, _F.TYPE_FLOAT, _F.LABEL_REPEATED, None),
                    ("center_y", 3, _F.TYPE_FLOAT, _F.LABEL_REPEATED, None)]),
    ("ScoredTrajectory", [("trajectory", 1, _F.TYPE_MESSAGE, _F.LABEL_OPTIONAL, "Trajectory"),
                          ("confidence", 2, _F.TYPE_FLOAT, _F.LABEL_OPTIONAL, None)]),
    ("SingleObjectPrediction", [
        ("object_id", 1, _F.TYPE_INT32, _F.LABEL_OPTIONAL, None),
        ("trajectories", 2, _F.TYPE_MESSAGE, _F.LABEL_REPEATED, "ScoredTrajectory")]),
    ("PredictionSet", [
        ("predictions", 1, _F.TYPE_MESSAGE, _F.LABEL_REPEATED, "SingleObjectPrediction")]),
    ("ObjectTrajectory", [("object_id", 1, _F.TYPE_INT32, _F.LABEL_OPTIONAL, None),
                          ("trajectory", 2, _F.TYPE_MESSAGE, _F.LABEL_OPTIONAL, "Trajectory")]),
    ("ScoredJointTrajectory", [
        ("trajectories", 2, _F.TYPE_MESSAGE, _F.LABEL_REPEATED, "ObjectTrajectory"),
        ("confidence", 3, _F.TYPE_FLOAT, _F.LABEL_OPTIONAL, None)]),
    ("JointPrediction", [
        ("joint_trajectories", 1, _F.TYPE_MESSAGE, _F.LABEL_REPEATED, "ScoredJointTrajectory")]),
    ("ChallengeScenarioPredictions", [
        ("scenario_id", 1, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("single_predictions", 2, _F.TYPE_MESSAGE, _F.LABEL_OPTIONAL, "PredictionSet"),
        ("joint_prediction", 3, _F.TYPE_MESSAGE, _F.LABEL_OPTIONAL, "JointPrediction")]),
    ("MotionChallengeSubmission", [
        ("scenario_predictions", 1, _F.TYPE_MESSAGE, _F.LABEL_REPEATED,
         "ChallengeScenarioPredictions"),
        ("submission_type", 2, _F.TYPE_ENUM, _F.LABEL_OPTIONAL,
         "MotionChallengeSubmission.SubmissionType"),
        ("account_name", 3, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("unique_method_name", 4, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("authors", 5, _F.TYPE_STRING, _F.LABEL_REPEATED, None),
        ("affiliation", 6, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("description", 7, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("method_link", 8, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("uses_lidar_data", 9, _F.TYPE_BOOL, _F.LABEL_OPTIONAL, None),
        ("uses_camera_data", 10, _F.TYPE_BOOL, _F.LABEL_OPTIONAL, None),
        ("uses_public_model_pretraining", 11, _F.TYPE_BOOL, _F.LABEL_OPTIONAL, None),
        ("num_model_parameters", 12, _F.TYPE_STRING, _F.LABEL_OPTIONAL, None),
        ("public_model_names", 13, _F.TYPE_STRING, _F.LABEL_REPEATED, None)]),
)
MOTION_PREDICTION = 1  # MotionChallengeSubmission.SubmissionType


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
  proto = descriptor_pb2.FileDescriptorProto(name="pnf_jax/motion_submission.proto",
                                             package=_PACKAGE, syntax="proto2")
  for name, fields in _MESSAGES:
    message = proto.message_type.add(name=name)
    for field, number, kind, label, type_name in fields:
      f = message.field.add(name=field, number=number, type=kind, label=label)
      if type_name:
        f.type_name = f".{_PACKAGE}.{type_name}"
      if label == _F.LABEL_REPEATED and kind == _F.TYPE_FLOAT:
        f.options.packed = True
    if name == "ChallengeScenarioPredictions":  # the prediction_set oneof
      message.oneof_decl.add(name="prediction_set")
      for f in message.field:
        if f.number in (2, 3):
          f.oneof_index = 0
    if name == "MotionChallengeSubmission":
      enum = message.enum_type.add(name="SubmissionType")
      for value, number in (("UNKNOWN", 0), ("MOTION_PREDICTION", 1),
                            ("INTERACTION_PREDICTION", 2)):
        enum.value.add(name=value, number=number)
  return proto


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())
MotionChallengeSubmission = message_factory.GetMessageClass(
    _POOL.FindMessageTypeByName(f"{_PACKAGE}.MotionChallengeSubmission"))


class SubmissionError(ValueError):
  """A submission the server would reject, with everything wrong named."""


@dataclasses.dataclass
class Header:
  """The submission's header fields (the server requires account_name, unique_method_name,
  the three `uses_*` flags and num_model_parameters)."""
  account_name: str
  unique_method_name: str
  num_model_parameters: str  # e.g. "7.3M": a number and one of K, M, B, T
  authors: Sequence[str] = ()
  affiliation: str = ""
  description: str = ""
  method_link: str = ""
  uses_lidar_data: bool = False
  uses_camera_data: bool = False
  uses_public_model_pretraining: bool = False
  public_model_names: Sequence[str] = ()


def parameter_count_text(count: int) -> str:
  """9_123_456 -> "9.1M" (the server's number-and-suffix form)."""
  for suffix, scale in (("T", 1e12), ("B", 1e9), ("M", 1e6), ("K", 1e3)):
    if count >= scale:
      return f"{count / scale:.1f}{suffix}"
  return f"{count}"


def build(scenario_id: np.ndarray, object_id: np.ndarray, trajectory: np.ndarray,
          score: np.ndarray, header: Header):
  """A MotionChallengeSubmission of rows (one per predicted object): scenario_id [R] str,
  object_id [R] int, trajectory [R,K,80,2] global frame (WOMD's 80 future steps), score
  [R,K]. Modes are written best first, at most 6; scenarios in order of first appearance."""
  if trajectory.ndim != 4 or trajectory.shape[2] != 80 or trajectory.shape[3] != 2:
    raise ValueError(f"trajectory {trajectory.shape}: expected [R,K,80,2], WOMD's 80 future "
                     "steps at 10 Hz (a nuScenes run writes the challenge JSON instead)")
  submission = MotionChallengeSubmission()
  _set_header(submission, header)
  scenarios = {}
  points = np.asarray(trajectory, np.float32)[:, :, SUBMISSION_STEPS]  # [R,K,16,2]
  for r in range(len(scenario_id)):
    sid = str(scenario_id[r])
    if sid not in scenarios:
      scenarios[sid] = submission.scenario_predictions.add(scenario_id=sid)
    prediction = scenarios[sid].single_predictions.predictions.add(object_id=int(object_id[r]))
    for k in np.argsort(-np.asarray(score[r]), kind="stable")[:MAX_TRAJECTORIES]:
      scored = prediction.trajectories.add(confidence=float(score[r, k]))
      scored.trajectory.center_x.extend(points[r, k, :, 0].tolist())
      scored.trajectory.center_y.extend(points[r, k, :, 1].tolist())
  return submission


def _set_header(submission, header: Header) -> None:
  submission.submission_type = MOTION_PREDICTION
  for field in dataclasses.fields(Header):
    value = getattr(header, field.name)
    if isinstance(value, (list, tuple)):
      getattr(submission, field.name).extend(list(value))
    elif value != "":
      setattr(submission, field.name, value)


def validate(submission, expected: Mapping[str, Sequence[int]]) -> None:
  """Raises SubmissionError unless every scenario of `expected` (scenario id -> its
  tracks_to_predict object ids) is present once, with each of its objects once and no other,
  each with 1 to 6 trajectories of 16 finite points and a finite confidence, and the header
  holds what the server requires."""
  problems = []
  if not submission.account_name:
    problems.append("account_name is empty (the email registered at waymo.com/open)")
  if not submission.unique_method_name:
    problems.append("unique_method_name is empty")
  if not re.fullmatch(r"\d+(\.\d+)?[KMBT]?", submission.num_model_parameters or ""):
    problems.append(f"num_model_parameters={submission.num_model_parameters!r}: expected a "
                    "number with a K, M, B or T suffix (e.g. 7.3M)")
  if submission.submission_type != MOTION_PREDICTION:
    problems.append(f"submission_type={submission.submission_type}: expected MOTION_PREDICTION")
  seen: dict[str, int] = {}
  for scenario in submission.scenario_predictions:
    sid = scenario.scenario_id
    seen[sid] = seen.get(sid, 0) + 1
    if sid not in expected:
      problems.append(f"scenario {sid}: not in the split")
      continue
    objects = [p.object_id for p in scenario.single_predictions.predictions]
    want = set(int(o) for o in expected[sid])
    missing = sorted(want - set(objects))
    extra = sorted(set(objects) - want)
    repeated = sorted(o for o in set(objects) if objects.count(o) > 1)
    for what, ids in (("missing", missing), ("not to be predicted", extra),
                      ("more than once", repeated)):
      if ids:
        problems.append(f"scenario {sid}: objects {ids} {what}")
    for p in scenario.single_predictions.predictions:
      n = len(p.trajectories)
      if not 1 <= n <= MAX_TRAJECTORIES:
        problems.append(f"scenario {sid} object {p.object_id}: {n} trajectories (1 to "
                        f"{MAX_TRAJECTORIES})")
      for t in p.trajectories:
        xs, ys = t.trajectory.center_x, t.trajectory.center_y
        if len(xs) != len(SUBMISSION_STEPS) or len(ys) != len(SUBMISSION_STEPS):
          problems.append(f"scenario {sid} object {p.object_id}: {len(xs)} x / {len(ys)} y "
                          f"points, expected {len(SUBMISSION_STEPS)}")
        elif not (all(map(math.isfinite, xs)) and all(map(math.isfinite, ys))
                  and math.isfinite(t.confidence)):
          problems.append(f"scenario {sid} object {p.object_id}: a non-finite point or "
                          "confidence")
  for sid, count in seen.items():
    if count > 1:
      problems.append(f"scenario {sid}: {count} times")
  absent = [sid for sid in expected if sid not in seen]
  if absent:
    problems.append(f"{len(absent)} scenarios of the split missing (first: {absent[:3]})")
  if problems:
    shown = problems[:20] + ([f"... and {len(problems) - 20} more"] if len(problems) > 20 else [])
    raise SubmissionError(f"the submission would be rejected ({len(problems)} problems):\n  "
                          + "\n  ".join(shown))


def write_archive(submission, path: str, num_shards: int = 1) -> list[str]:
  """Writes `submission` as `num_shards` binary protos (each with the header and a share of
  the scenarios) packed into the tar.gz at `path`; returns the member names."""
  num_shards = max(1, min(num_shards, len(submission.scenario_predictions) or 1))
  names = []
  with tarfile.open(path, "w:gz") as archive:
    for i in range(num_shards):
      shard = MotionChallengeSubmission()
      shard.CopyFrom(submission)
      del shard.scenario_predictions[:]
      shard.scenario_predictions.extend(submission.scenario_predictions[i::num_shards])
      data = shard.SerializeToString()
      info = tarfile.TarInfo(SHARD_NAME.format(i, num_shards))
      info.size = len(data)
      archive.addfile(info, io.BytesIO(data))
      names.append(info.name)
  return names


def read_archive(path: str):
  """The submission in a tar.gz of `write_archive` (or the server's format): its shards'
  scenarios merged under the first shard's header."""
  merged = None
  with tarfile.open(path, "r:gz") as archive:
    for member in sorted(archive.getmembers(), key=lambda m: m.name):
      if not member.isfile():
        continue
      shard = MotionChallengeSubmission.FromString(archive.extractfile(member).read())
      if merged is None:
        merged = shard
      else:
        merged.scenario_predictions.extend(shard.scenario_predictions)
  if merged is None:
    raise SubmissionError(f"{path}: no submission protos in the archive")
  return merged
