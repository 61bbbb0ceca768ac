"""The precompute: selection, aligned sidecars, cache reuse, dry run, stops and resumption."""

import os
import pathlib

import numpy as np
import pytest

from pnf_jax.data import sidecar
from pnf_jax.mllm import annotate, cache, config, encode, manifest, vocab
from pnf_jax.mllm.backends import base
from tests.mllm import fake_llm_server as fake
from tests.mllm import shards


def _config(**kw):
  c = config.get_mllm_config()
  c.progress = False
  c.concurrency = 4
  c.retry.base_delay_s, c.retry.max_delay_s, c.retry.timeout_s = 0.01, 0.05, 3.0
  for k, v in kw.items():
    setattr(c, k, v)
  return c


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp("data")
  return root, shards.write_dataset(root, num_shards=2, records_per_shard=3)


def test_selection_targets_nearest_no_sdc_cyclists_by_setting(dataset):
  _, paths = dataset
  a = annotate.read_shard_arrays(paths[0])
  assert a.step == 10 and len(a) == 3
  sel = annotate.select_agents(a, num_context_agents=2)
  assert not sel[:, 0].any()  # the SDC
  assert sel[(a.agent_type == 3) & a.is_target & a.valid].all()  # cyclist targets are asked
  paper = annotate.select_agents(a, 2, vocab.PAPER_AGENT_CLASSES)
  assert not paper[a.agent_type == 3].any()  # the paper's two prompts: no cyclist
  assert (a.agent_type == 3).any()
  assert (sel | ~(a.is_target & a.valid)).all()  # every valid target
  r = 0
  ok = annotate.askable(a)[r]
  for t in np.flatnonzero(a.is_target[r]):
    d = np.linalg.norm(a.xy[r] - a.xy[r, t], axis=-1)
    d[~ok] = np.inf
    d[t] = np.inf
    assert sel[r, np.argsort(d)[:2]].all()
  assert sel[r].sum() <= a.is_target[r].sum() * 3


def test_end_to_end_sidecars_then_a_second_run_makes_no_request(dataset, tmp_path):
  _, paths = dataset
  out = str(tmp_path / "side")
  c = _config(num_context_agents=3, max_agents_per_request=3)
  r1 = annotate.annotate(paths, out, c)
  assert r1.finished and r1.shards_written == 2 and r1.duplicates == 0
  assert r1.requests_made == r1.answered == r1.requests_planned > 6
  with cache.ResponseCache(os.path.join(out, "mllm_cache.sqlite")) as db:
    assert db.count() == r1.requests_planned
  for p in paths:
    ids, agent, scene = sidecar.read_shard(sidecar.sidecar_path(p, out), *vocab.MULTIHOT_DIMS)
    arrays = annotate.read_shard_arrays(p)
    assert ids == arrays.scenario_ids
    sel = annotate.select_agents(arrays, 3)
    assert ((agent.sum(-1) > 0) == sel).all()  # exactly the chosen agents, others all zero
    assert (scene[:, vocab.scene_flag_column()] == 1).all()
    for r in range(len(ids)):
      for slot in np.flatnonzero(sel[r]):
        cls, ans = encode.decode_agent(agent[r, slot])
        assert cls == vocab.WOMD_TYPE_TO_CLASS[arrays.agent_type[r, slot]]
        assert set(ans) == set(vocab.question_set(cls).names)
  m = manifest.read_manifest(out)
  assert m["simulated"] and "SIMULATED" in m["label"] and len(m["shards"]) == 2
  before = {p: open(sidecar.sidecar_path(p, out), "rb").read() for p in paths}
  r2 = annotate.annotate(paths, out, c)
  assert r2.requests_made == 0 and r2.cache_hits == r1.requests_planned and r2.finished
  assert all(open(sidecar.sidecar_path(p, out), "rb").read() == before[p] for p in paths)
  with pytest.raises(ValueError, match="other settings"):
    annotate.annotate(paths, out, _config(time_offset_s=1))


def test_latency_offset_uses_the_earlier_step(dataset, tmp_path):
  _, paths = dataset
  assert [annotate.annotation_step(k) for k in (0, 1, 2)] == [10, 0, 0]
  a0 = annotate.read_shard_arrays(paths[0], 0)
  a1 = annotate.read_shard_arrays(paths[0], 1)
  late = 11  # tests/mllm/shards.py: the last agent is invalid for steps 0..4
  assert a0.valid[:, late].all() and not a1.valid[:, late].any()
  assert not np.allclose(a0.xy[:, 1], a1.xy[:, 1])
  out = str(tmp_path / "k1")
  r = annotate.annotate(paths[:1], out, _config(time_offset_s=1, num_context_agents=20))
  _, agent, _ = sidecar.read_shard(sidecar.sidecar_path(paths[0], out), *vocab.MULTIHOT_DIMS)
  assert r.finished and agent[:, late].sum() == 0
  assert manifest.read_manifest(out)["time_offset_s"] == 1


def test_dry_run_counts_without_sending(dataset, tmp_path):
  _, paths = dataset
  out = str(tmp_path / "dry")
  c = _config()
  c.pricing.input_per_mtok, c.pricing.output_per_mtok = 1.0, 4.0
  r = annotate.annotate(paths, out, c, dry_run=True)
  assert r.requests_made == 0 and r.requests_planned > 0 and r.shards_written == 0
  assert r.estimated_input_tokens > 300 * r.requests_planned
  expected = (r.estimated_input_tokens * 1.0 + r.estimated_output_tokens * 4.0) / 1e6
  assert r.estimated_cost == pytest.approx(expected)
  assert not [f for f in os.listdir(out) if f.startswith("mllm-")]


def test_transient_errors_are_retried(dataset, tmp_path):
  _, paths = dataset
  c = _config()
  c.simulated.transient_error_rate = 0.3
  r = annotate.annotate(paths[:1], str(tmp_path / "t"), c)
  assert r.finished and r.retries > 0 and r.answered == r.requests_planned
  assert r.requests_made == r.answered + r.retries
  # The failures are seeded by request and attempt: a second run fails the same attempts.
  again = annotate.annotate(paths[:1], str(tmp_path / "t2"), c)
  assert again.retries == r.retries


def test_cost_ceiling_stops_without_partial_sidecars_then_resumes(dataset, tmp_path):
  _, paths = dataset
  out = str(tmp_path / "cost")
  from pnf_jax.mllm.backends import factory
  c = _config(max_cost=0.004, concurrency=1)
  b = factory.create_backend(c)
  b.pricing = base.Pricing(input_per_mtok=1.0, output_per_mtok=1.0)  # ~0.0006 $ a request
  r1 = annotate.annotate(paths, out, c, backend=b)
  assert r1.stopped.startswith("cost ceiling") and r1.shards_incomplete >= 1
  assert r1.cost < 0.004 + 0.002
  written = [p for p in paths if os.path.exists(sidecar.sidecar_path(p, out))]
  assert len(written) == r1.shards_written < 2
  c.max_cost = 0.0
  b2 = factory.create_backend(c)
  r2 = annotate.annotate(paths, out, c, backend=b2)
  assert r2.finished and r2.duplicates == 0
  assert r1.answered + r2.answered == r2.requests_planned


def _fake_answer(path, body):
  return fake.gemini_ok(fake.table_answer(body["contents"][0]["parts"][-1]["text"],
                                          "<SUNNY> <DAY> <HIGHWAY> <NO>"))


def test_gemini_per_day_quota_stops_cleanly_and_resumes(dataset, tmp_path, monkeypatch):
  _, paths = dataset
  monkeypatch.setenv("GOOGLE_API_KEY", "SECRET-KEY-42")
  out = str(tmp_path / "gem")
  c = _config(backend="gemini", model="gemini-fake", concurrency=1)
  quota = fake.gemini_error(429, status_name="RESOURCE_EXHAUSTED", details=[
      {"@type": "type.googleapis.com/google.rpc.QuotaFailure",
       "violations": [{"quotaId": "GenerateRequestsPerDayPerProjectPerModel"}]}])
  with fake.FakeLLMServer(responder=_fake_answer) as s:
    c.base_url = s.url
    calls = []
    original = s.responder
    s.responder = lambda p, b: (calls.append(1), quota if len(calls) == 5 else original(p, b))[1]
    r1 = annotate.annotate(paths, out, c)
    assert "QuotaExhausted" in r1.stopped and r1.answered == 4
    assert r1.shards_incomplete >= 1
    s.responder = original
    r2 = annotate.annotate(paths, out, c)
    # Without images every SC prompt is the same content: one answer serves all scenes.
    unique = r1.answered + r2.answered
    assert r2.finished and r2.requests_made == unique - 4 and r2.duplicates == 0
    assert len(s.requests) == unique + 1  # the one refused attempt
    assert r2.defects == {}
  _, agent, scene = sidecar.read_shard(sidecar.sidecar_path(paths[0], out), *vocab.MULTIHOT_DIMS)
  assert encode.decode_scene(scene[0])["road_type"] == "HIGHWAY"
  for root, _, files in os.walk(out):  # the key is never written anywhere
    for f in files:
      assert b"SECRET-KEY-42" not in pathlib.Path(root, f).read_bytes(), f
  assert "SECRET-KEY-42" not in r2.table()


def test_real_womd_record(womd_fixture):
  a = annotate.read_shard_arrays(str(womd_fixture))
  assert len(a) == 1 and a.is_target.any()
  planned = annotate.plan_requests(str(womd_fixture), a, _config())
  kinds = [p.request.kind for p in planned]
  assert kinds.count("scene") == 1 and len(kinds) >= 2
  assert all(0 not in p.request.agent_slots or not a.is_sdc[0, 0] for p in planned)


def test_json_mode_replay_and_reparse(dataset, tmp_path):
  _, paths = dataset
  out = str(tmp_path / "json")
  c = _config(mode="json")
  r1 = annotate.annotate(paths[:1], out, c)
  assert r1.finished and r1.answered == r1.requests_planned
  before = sidecar.read_shard(sidecar.sidecar_path(paths[0], out), *vocab.MULTIHOT_DIMS)
  db_path = os.path.join(out, "mllm_cache.sqlite")
  import sqlite3
  with sqlite3.connect(db_path) as db:  # as if an older parser had parsed these answers
    db.execute("UPDATE answers SET parser_version='old', answers_json='[]'")
  replay = _config(mode="json", backend="replay", replay_backend="simulated")
  r2 = annotate.annotate(paths[:1], out, replay)
  assert r2.requests_made == 0 and r2.cache_hits == r1.requests_planned and r2.finished
  after = sidecar.read_shard(sidecar.sidecar_path(paths[0], out), *vocab.MULTIHOT_DIMS)
  assert (before[1] == after[1]).all() and (before[2] == after[2]).all()
  with cache.ResponseCache(db_path) as db:
    assert all(a.parser_version != "old" for a in db.get_many(db.keys()).values())
  # Replay never calls out: what the cache lacks fails and stays zero.
  r3 = annotate.annotate(paths[1:], str(tmp_path / "json2"), replay)
  assert r3.failed == r3.requests_planned and r3.requests_made == r3.answered == 0


def test_missing_api_key_is_a_clear_error_not_a_hang(dataset, tmp_path, monkeypatch):
  _, paths = dataset
  for k in ("GOOGLE_API_KEY", "GEMINI_API_KEY"):
    monkeypatch.delenv(k, raising=False)
  c = _config(backend="gemini", model="gemini-fake", base_url="http://127.0.0.1:9", concurrency=1)
  with pytest.raises(ValueError, match="GOOGLE_API_KEY"):
    annotate.annotate(paths, str(tmp_path / "nokey"), c)
