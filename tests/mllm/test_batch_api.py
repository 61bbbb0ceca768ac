"""Batch-API mode with the real SDKs against fake Gemini / OpenAI batch endpoints."""

import json
import os

import pytest

from pnf_jax.data import sidecar
from pnf_jax.mllm import annotate, cache, config, vocab
from pnf_jax.mllm.backends import factory
from pnf_jax.mllm.images import create as images_lib
from tests.mllm import fake_llm_server as fake
from tests.mllm import shards


def _text_for(prompt: str) -> str:
  return fake.table_answer(prompt)


class FakeBatches:
  """Stateful batch endpoints; `fail_jobs` makes those job numbers end failed."""

  def __init__(self, api, polls_until_done=1, fail_jobs=()):
    self.api = api
    self.jobs = {}
    self.files = {}
    self.creates = 0
    self.online = 0
    self.polls_until_done = polls_until_done
    self.fail_jobs = set(fail_jobs)
    self.images = {}  # request key -> [(MIME type, bytes)] the job carried, in order

  def __call__(self, path, body):
    path, _, _ = path.partition("?")
    if path.endswith(":generateContent"):
      self.online += 1
      return fake.gemini_ok(_text_for(body["contents"][0]["parts"][-1]["text"]))
    if path == "/v1/chat/completions":
      self.online += 1
      return fake.openai_ok(_text_for(body["messages"][0]["content"][-1]["text"]))
    if path.endswith(":batchGenerateContent"):
      return self._gemini_create(body)
    if path == "/v1/files":
      return self._upload(body)
    if path.startswith("/v1/files/") and path.endswith("/content"):
      return {"status": 200, "raw": self.files[path.split("/")[3]]}
    if path == "/v1/batches" and body is None:  # list
      jobs = [j for j in self.jobs.values() if j["api"] == self.api]
      if self.api == "gemini":
        return {"status": 200, "body": {"operations": [self._gemini_job(j) for j in jobs]}}
      return {"status": 200, "body": {"object": "list", "has_more": False,
                                      "data": [self._openai_job(j) for j in jobs]}}
    if path == "/v1/batches":
      return self._openai_create(body)
    if path.startswith("/v1/batches/"):
      rest = path[len("/v1/batches/"):]
      if self.api == "gemini":
        return {"status": 200, "body": self._poll_gemini("batches/" + rest)}
      return {"status": 200, "body": self._poll_openai(rest)}
    return {"status": 404, "body": {"error": {"code": 404, "message": f"no route {path}"}}}

  # Gemini
  def _gemini_create(self, body):
    self.creates += 1
    n = len(self.jobs)
    reqs = body["batch"]["inputConfig"]["requests"]["requests"]
    for r in reqs:
      self.images[r["metadata"]["key"]] = [
          (fake.inline_image(p))
          for p in r["request"]["contents"][0]["parts"][:-1]]
    job = {"api": "gemini", "name": f"batches/job{n}", "display": body["batch"].get("displayName"),
           "polls": 0, "n": n,
           "items": [(r["metadata"]["key"], r["request"]["contents"][0]["parts"][-1]["text"])
                     for r in reqs]}
    self.jobs[job["name"]] = job
    return {"status": 200, "body": self._gemini_job(job)}

  def _gemini_job(self, job, state="BATCH_STATE_PENDING"):
    return {"name": job["name"], "metadata": {
        "@type": "type.googleapis.com/google.ai.generativelanguage.v1main.GenerateContentBatch",
        "displayName": job["display"], "state": state, "model": "models/gemini-fake"}}

  def _poll_gemini(self, name):
    job = self.jobs[name]
    job["polls"] += 1
    if job["polls"] <= self.polls_until_done:
      return self._gemini_job(job, "BATCH_STATE_RUNNING")
    if job["n"] in self.fail_jobs:
      return self._gemini_job(job, "BATCH_STATE_FAILED")
    out = self._gemini_job(job, "BATCH_STATE_SUCCEEDED")
    out["metadata"]["output"] = {"inlinedResponses": {"inlinedResponses": [
        {"response": fake.gemini_ok(_text_for(text))["body"], "metadata": {"key": key}}
        for key, text in job["items"]]}}
    return out

  # OpenAI
  def _upload(self, raw):
    marker = b"\r\n\r\n"
    start = raw.index(b'filename="')
    content = raw[raw.index(marker, start) + 4:]
    content = content[:content.rindex(b"\r\n--")]
    fid = f"file-{len(self.files)}"
    self.files[fid] = content.decode()
    return {"status": 200, "body": {"id": fid, "object": "file", "bytes": len(content),
                                    "created_at": 0, "filename": "b.jsonl", "purpose": "batch",
                                    "status": "processed"}}

  def _openai_create(self, body):
    self.creates += 1
    n = len(self.jobs)
    lines = [json.loads(l) for l in self.files[body["input_file_id"]].splitlines() if l.strip()]
    for l in lines:
      self.images[l["custom_id"]] = [fake.data_url_image(p)
                                     for p in l["body"]["messages"][0]["content"][:-1]]
    job = {"api": "openai", "name": f"batch_{n}", "n": n, "polls": 0,
           "metadata": body.get("metadata"), "input": body["input_file_id"],
           "items": [(l["custom_id"], l["body"]["messages"][0]["content"][-1]["text"])
                     for l in lines]}
    self.jobs[job["name"]] = job
    return {"status": 200, "body": self._openai_job(job)}

  def _openai_job(self, job, status="validating", output=None):
    return {"id": job["name"], "object": "batch", "endpoint": "/v1/chat/completions",
            "input_file_id": job["input"], "completion_window": "24h", "status": status,
            "created_at": 0, "metadata": job["metadata"], "output_file_id": output}

  def _poll_openai(self, name):
    job = self.jobs[name]
    job["polls"] += 1
    if job["polls"] <= self.polls_until_done:
      return self._openai_job(job, "in_progress")
    if job["n"] in self.fail_jobs:
      return self._openai_job(job, "failed")
    fid = f"file-out{job['n']}"
    self.files[fid] = "\n".join(json.dumps({
        "id": f"r{i}", "custom_id": key, "error": None,
        "response": {"status_code": 200, "body": fake.openai_ok(_text_for(text))["body"]}})
        for i, (key, text) in enumerate(job["items"]))
    return self._openai_job(job, "completed", fid)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp("batchdata")
  return shards.write_dataset(root, num_shards=2, records_per_shard=2, seed=5)


def _config(backend, url, **batch):
  c = config.get_mllm_config()
  c.progress = False
  c.backend, c.model = backend, ("gemini-fake" if backend == "gemini" else "qwen-fake")
  c.base_url = url if backend == "gemini" else url + "/v1"
  c.retry.base_delay_s, c.retry.timeout_s = 0.01, 5.0
  c.batch.enabled, c.batch.poll_s, c.batch.max_requests_per_job = True, 0.01, 5
  for k, v in batch.items():
    setattr(c.batch, k, v)
  return c


@pytest.mark.parametrize("backend", ["gemini", "openai"])
def test_batch_mode_end_to_end(backend, dataset, tmp_path, monkeypatch):
  monkeypatch.setenv("GOOGLE_API_KEY", "k")
  monkeypatch.setenv("OPENAI_API_KEY", "k")
  svc = FakeBatches(backend, polls_until_done=1)
  out = str(tmp_path / "side")
  with fake.FakeLLMServer(responder=svc) as s:
    c = _config(backend, s.url)
    r = annotate.annotate(dataset, out, c)
    assert r.finished, r.table()
    assert svc.online == 0 and r.requests_made == 0  # everything came from the jobs
    assert r.batch["jobs_created"] == svc.creates >= 2 and r.batch["answered"] > 0
    assert r.defects == {}
    again = annotate.annotate(dataset, out, c)
    assert again.finished and svc.creates == r.batch["jobs_created"] and svc.online == 0
  # The jobs carried the rendered images of every request, byte for byte, in order.
  planned = {}
  with cache.ResponseCache(os.path.join(out, "mllm_cache.sqlite")) as db:
    annotator = annotate.Annotator(factory.create_backend(c), db, c, out,
                                   images_lib.create_image_source(c))
    for path in dataset:
      planned.update({p.key: p.request.images for p in annotator._load(path, True).planned})
  assert set(svc.images) == set(planned)
  for key, sent in svc.images.items():
    assert [b for _, b in sent] == list(planned[key]) and len(sent) == 1
    assert all(m == "image/png" for m, _ in sent)
  _, _, scene = sidecar.read_shard(sidecar.sidecar_path(dataset[0], out), *vocab.MULTIHOT_DIMS)
  assert (scene[:, vocab.scene_column("intersection", "YES")] == 1).all()


@pytest.mark.parametrize("backend", ["gemini", "openai"])
def test_crash_between_create_and_store_makes_no_duplicate_job(backend, dataset, tmp_path,
                                                                monkeypatch):
  monkeypatch.setenv("GOOGLE_API_KEY", "k")
  monkeypatch.setenv("OPENAI_API_KEY", "k")
  svc = FakeBatches(backend, polls_until_done=0)
  out = str(tmp_path / "side")
  real = cache.ResponseCache.set_batch_job_name
  calls = []

  def crash_once(self, display, name):
    calls.append(name)
    if len(calls) == 1:
      raise KeyboardInterrupt("killed right after the job was created")
    return real(self, display, name)
  with fake.FakeLLMServer(responder=svc) as s:
    c = _config(backend, s.url, look_up_before_create=False)
    monkeypatch.setattr(cache.ResponseCache, "set_batch_job_name", crash_once)
    with pytest.raises(KeyboardInterrupt):
      annotate.annotate(dataset, out, c)
    assert svc.creates == 1
    r = annotate.annotate(dataset, out, c)
    assert r.finished and r.batch["jobs_resumed"] == 1
    planned_unique = r.batch["answered"]
    assert svc.creates == r.batch["jobs_created"] + 1  # the first job was adopted, not redone
    assert sum(len(j["items"]) for j in svc.jobs.values()) == planned_unique
    assert svc.online == 0


def test_failed_job_falls_back_online(dataset, tmp_path, monkeypatch):
  monkeypatch.setenv("GOOGLE_API_KEY", "k")
  svc = FakeBatches("gemini", polls_until_done=0, fail_jobs={0})
  with fake.FakeLLMServer(responder=svc) as s:
    r = annotate.annotate(dataset, str(tmp_path / "side"), _config("gemini", s.url))
    assert r.finished and r.batch["jobs_failed"] == 1
    assert svc.online == len(svc.jobs["batches/job0"]["items"]) == r.answered


def test_jobs_split_by_count_and_size():
  from pnf_jax.mllm import batch_api
  from pnf_jax.mllm.backends import base
  img = base.MLLMRequest(kind="scene", mode="table", prompt="p", images=(b"x" * 3000,))
  small = base.MLLMRequest(kind="scene", mode="table", prompt="p")
  chunks = list(batch_api._chunks([(str(i), img) for i in range(10)], 100, 9100))
  assert [len(c) for c in chunks] == [2, 2, 2, 2, 2]  # ~4.5 kB each, 9.1 kB a job
  assert [len(c) for c in batch_api._chunks([(str(i), small) for i in range(7)], 3, 10**9)] == [
      3, 3, 1]
