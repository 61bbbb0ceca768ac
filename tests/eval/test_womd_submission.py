"""The WOMD challenge submission: official wire format, round trips, the validator, the tool."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from pnf_jax.eval import womd_submission as ws
from pnf_jax.train import predict

REPO = pathlib.Path(__file__).resolve().parents[2]
HEADER = ws.Header("me@example.com", "pnf_test", "7.3M", authors=["A", "B"],
                   public_model_names=["gemini-1.5-flash"], uses_public_model_pretraining=True)


def _rows(seed=0, scenarios=(("s0", (3, 5)), ("s1", (7,)))):
  rng = np.random.default_rng(seed)
  sid = np.array([s for s, objects in scenarios for _ in objects])
  oid = np.array([o for _, objects in scenarios for o in objects], np.int32)
  return (sid, oid, rng.normal(size=(len(oid), 6, 80, 2)).astype(np.float32) * 10,
          rng.random((len(oid), 6)).astype(np.float32))


def test_the_wire_format_has_the_official_field_numbers():
  """Hand-encoded bytes (tag = field number << 3 | wire type) of the official numbering."""
  s = ws.MotionChallengeSubmission(account_name="a", num_model_parameters="1M",
                                   uses_camera_data=True, submission_type=1)
  s.public_model_names.append("g")
  assert s.SerializeToString() == (b"\x10\x01" b"\x1a\x01a" b"\x50\x01" b"\x62\x021M"
                                   b"\x6a\x01g")
  scenario = ws.MotionChallengeSubmission().scenario_predictions.add(scenario_id="x")
  scored = scenario.single_predictions.predictions.add(object_id=5).trajectories.add(
      confidence=0.5)
  scored.trajectory.center_x.append(1.0)
  scored.trajectory.center_y.append(2.0)
  trajectory = b"\x12\x04" + np.float32(1).tobytes() + b"\x1a\x04" + np.float32(2).tobytes()
  scored_bytes = b"\x0a" + bytes([len(trajectory)]) + trajectory + b"\x15" + \
      np.float32(0.5).tobytes()
  single = b"\x08\x05" + b"\x12" + bytes([len(scored_bytes)]) + scored_bytes
  prediction_set = b"\x0a" + bytes([len(single)]) + single
  assert scenario.SerializeToString() == (b"\x0a\x01x" + b"\x12" + bytes([len(prediction_set)])
                                          + prediction_set)


def test_build_keeps_the_official_steps_best_mode_first_and_round_trips():
  sid, oid, trajectory, score = _rows()
  submission = ws.build(sid, oid, trajectory, score, HEADER)
  again = ws.MotionChallengeSubmission.FromString(submission.SerializeToString())
  assert [s.scenario_id for s in again.scenario_predictions] == ["s0", "s1"]
  assert again.authors == ["A", "B"] and again.num_model_parameters == "7.3M"
  first = again.scenario_predictions[0].single_predictions.predictions[1]
  assert first.object_id == 5 and len(first.trajectories) == 6
  best = int(np.argmax(score[1]))
  np.testing.assert_allclose(first.trajectories[0].trajectory.center_x,
                             trajectory[1, best, 4::5, 0], rtol=1e-6)
  assert len(first.trajectories[0].trajectory.center_y) == 16
  confidences = [t.confidence for t in first.trajectories]
  assert confidences == sorted(confidences, reverse=True)
  ws.validate(again, {"s0": [3, 5], "s1": [7]})
  path = pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"sub-{os.getpid()}.tar.gz"
  try:
    assert len(ws.write_archive(submission, str(path), num_shards=2)) == 2
    merged = ws.read_archive(str(path))
  finally:
    path.unlink(missing_ok=True)
  assert sorted(s.scenario_id for s in merged.scenario_predictions) == ["s0", "s1"]
  assert merged.account_name == "me@example.com"


def test_the_validator_names_a_missing_object_a_duplicate_a_nan_and_the_header():
  sid, oid, trajectory, score = _rows()
  expected = {"s0": [3, 5, 9], "s1": [7], "s2": [1]}
  trajectory[2, 0, 9, 1] = np.nan
  submission = ws.build(np.append(sid, "s0"), np.append(oid, 3), np.concatenate(
      [trajectory, trajectory[:1]]), np.concatenate([score, score[:1]]),
      ws.Header("", "pnf", "lots"))
  too_many = submission.scenario_predictions[1].single_predictions.predictions[0]
  too_many.trajectories.extend(list(too_many.trajectories)[:1])
  with pytest.raises(ws.SubmissionError) as error:
    ws.validate(submission, expected)
  text = str(error.value)
  for wanted in ("objects [9] missing", "objects [3] more than once", "object 7: a non-finite",
                 "object 7: 7 trajectories", "['s2']", "account_name is empty",
                 "num_model_parameters='lots'"):
    assert wanted in text, (wanted, text)


def _write_predictions(path, sid, oid, trajectory, score, **metadata):
  n = len(oid)
  np.savez(path, scenario_id=sid, object_id=oid, object_type=np.ones(n, np.int32),
           target_slot=np.zeros(n, np.int32), trajectory=trajectory, score=score,
           gt_trajectory=np.zeros((n, 91, 7), np.float32), gt_valid=np.zeros((n, 91), bool),
           metadata=np.array(json.dumps({"format": predict.FORMAT_VERSION, **metadata})))


def test_export_and_check_the_real_records_split_and_the_tool_refuses_a_gap(womd_fixture,
                                                                             tmp_path):
  from pnf_jax.data import records  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import submission  # pylint: disable=g-import-not-at-top
  expected = records.objects_to_predict([str(womd_fixture)])
  ((scenario, objects),) = expected.items()
  assert len(objects) > 1
  rows = _rows(scenarios=((scenario, tuple(objects)),))
  meta = dict(checkpoint_step=10, eval_files=str(womd_fixture), num_params=5_740_491,
              model={"pnf": {"enabled": True}})
  _write_predictions(tmp_path / "p.npz", *rows, **meta)
  _write_predictions(tmp_path / "short.npz", *(r[1:] for r in rows), **meta)
  fields = dict(account_name="me@example.com", unique_method_name="pnf_test")
  header = lambda m: submission.header_of(m, public_model_names=["gemini-1.5-flash"],  # noqa: E731
                                          **fields)
  out = tmp_path / "s.tar.gz"
  assert "1 scenarios" in submission.export(str(tmp_path / "p.npz"), str(out), header)
  assert "valid, 1 scenarios" in submission.check(str(out), str(womd_fixture))
  made = ws.read_archive(str(out))
  assert made.num_model_parameters == "5.7M" and list(made.public_model_names) == [
      "gemini-1.5-flash"] and made.uses_public_model_pretraining
  with pytest.raises(ValueError, match="--public_model_names"):
    submission.header_of(meta, **fields)
  # The command line: a predictions file missing an object is refused in one line, exit 2,
  # and nothing is written.
  done = subprocess.run(
      [sys.executable, str(REPO / "tools" / "export_submission.py"),
       f"--predictions={tmp_path / 'short.npz'}", f"--out={tmp_path / 'x.tar.gz'}",
       "--account_name=me@example.com", "--unique_method_name=pnf_test",
       "--public_model_names=gemini-1.5-flash"],
      capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
  assert done.returncode == 2 and f"objects [{objects[0]}] missing" in done.stderr, done.stderr
  assert not (tmp_path / "x.tar.gz").exists()
