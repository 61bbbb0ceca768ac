"""Batch-API mode: Gemini batches (inlined requests) and OpenAI `/v1/batches` (a JSONL file).

About half the price of online requests, with hours of latency. Every request carries its
cache key (Gemini: `metadata.key`; OpenAI: `custom_id`), so results land in the same cache as
online answers and the normal precompute then writes the sidecars from cache hits.

No duplicate jobs after a crash: before a job is created its display name (a hash of its
keys) is stored as CREATING; the job name the API returns is stored before any polling. On a
re-run, open jobs are polled instead of re-created, and a CREATING entry is first looked up
remotely by display name (the crash may have come between create and store). A job that
ends FAILED/EXPIRED/CANCELLED leaves its requests unanswered: the online pass that follows
asks for them (`config.mllm.batch.online_fallback`).
"""

from __future__ import annotations

import abc
import asyncio
import dataclasses
import hashlib
import io
import json
import time
from typing import Callable, Sequence

from pnf_jax.mllm import cache as cache_lib
from pnf_jax.mllm import parse
from pnf_jax.mllm.backends import base, gemini, openai_compat
from pnf_jax.mllm.images import codec

RUNNING, SUCCEEDED, FAILED = "RUNNING", "SUCCEEDED", "FAILED"


@dataclasses.dataclass
class BatchReport:
  jobs_created: int = 0
  jobs_resumed: int = 0
  jobs_failed: int = 0
  answered: int = 0
  errors: int = 0
  cost: float = 0.0


class BatchClient(abc.ABC):
  """One provider's batch endpoints, in the normalised states RUNNING/SUCCEEDED/FAILED."""
  max_job_bytes = 190_000_000  # request payload per job (base64 images included)

  @abc.abstractmethod
  async def find(self, display_name: str) -> str | None:
    """The name of an existing job with this display name, if any."""

  @abc.abstractmethod
  async def create(self, display_name: str, items: Sequence[tuple[str, base.MLLMRequest]]
                   ) -> str:
    """Creates a job; returns its name."""

  @abc.abstractmethod
  async def state(self, name: str) -> str: ...

  @abc.abstractmethod
  async def results(self, name: str) -> dict[str, base.MLLMResponse | str]:
    """Cache key -> response, or an error message for a request that failed."""


class GeminiBatchClient(BatchClient):
  """client.batches on the google-genai SDK (inlined requests: jobs stay under 20 MB)."""
  max_job_bytes = 19_000_000

  def __init__(self, backend):
    self.backend = backend

  async def find(self, display_name):
    pager = await self.backend._aio().batches.list(config={"page_size": 100})
    async for job in pager:
      if job.display_name == display_name:
        return job.name
    return None

  async def create(self, display_name, items):
    from google.genai import types  # pylint: disable=g-import-not-at-top
    src = []
    for key, req in items:
      parts = [types.Part.from_bytes(data=b, mime_type=codec.mime_type(b)) for b in req.images]
      parts.append(types.Part.from_text(text=req.prompt))
      src.append(types.InlinedRequest(contents=[types.Content(role="user", parts=parts)],
                                      config=self.backend._config(req), metadata={"key": key}))
    job = await self.backend._aio().batches.create(model=self.backend.model, src=src,
                                                   config={"display_name": display_name})
    return job.name

  async def state(self, name):
    job = await self.backend._aio().batches.get(name=name)
    s = str(getattr(job.state, "value", job.state))
    return SUCCEEDED if s.endswith("SUCCEEDED") else FAILED if s.endswith(
        ("FAILED", "CANCELLED", "EXPIRED")) else RUNNING

  async def results(self, name):
    job = await self.backend._aio().batches.get(name=name)
    out: dict[str, base.MLLMResponse | str] = {}
    for r in (job.dest.inlined_responses or []) if job.dest else []:
      key = (r.metadata or {}).get("key")
      if key is None:
        continue
      out[key] = gemini._to_response(r.response) if r.response is not None else (
          f"batch error: {r.error}")
    return out


class OpenAIBatchClient(BatchClient):
  """files + batches on the openai SDK (up to 50,000 requests / 200 MB a file)."""

  def __init__(self, backend):
    self.backend = backend

  async def find(self, display_name):
    client = self.backend._get_client()
    page = await client.batches.list(limit=100)
    for b in page.data:
      if (b.metadata or {}).get("pnf_display_name") == display_name:
        return b.id
    return None

  async def create(self, display_name, items):
    client = self.backend._get_client()
    lines = [json.dumps({"custom_id": key, "method": "POST", "url": "/v1/chat/completions",
                         "body": self.backend._body(req)}) for key, req in items]
    f = await client.files.create(file=(f"{display_name}.jsonl",
                                        io.BytesIO("\n".join(lines).encode())), purpose="batch")
    b = await client.batches.create(input_file_id=f.id, endpoint="/v1/chat/completions",
                                    completion_window="24h",
                                    metadata={"pnf_display_name": display_name})
    return b.id

  async def state(self, name):
    b = await self.backend._get_client().batches.retrieve(name)
    return SUCCEEDED if b.status == "completed" else FAILED if b.status in (
        "failed", "expired", "cancelled") else RUNNING

  async def results(self, name):
    import openai  # pylint: disable=g-import-not-at-top
    client = self.backend._get_client()
    b = await client.batches.retrieve(name)
    out: dict[str, base.MLLMResponse | str] = {}
    for file_id in (b.output_file_id, b.error_file_id):
      if not file_id:
        continue
      content = await client.files.content(file_id)
      for line in content.text.splitlines():
        if not line.strip():
          continue
        row = json.loads(line)
        resp = row.get("response") or {}
        if resp.get("status_code") == 200:
          completion = openai.types.chat.ChatCompletion.model_validate(resp["body"])
          out[row["custom_id"]] = openai_compat._to_response(completion)
        else:
          out[row["custom_id"]] = f"batch error: {row.get('error') or resp}"
    return out


def batch_client_for(backend: base.Backend) -> BatchClient:
  if backend.name == "gemini":
    return GeminiBatchClient(backend)
  if backend.name == "openai":
    return OpenAIBatchClient(backend)
  raise ValueError(f"backend {backend.name!r} has no batch API (use gemini or openai)")


def display_name(keys: Sequence[str]) -> str:
  return "pnf-" + hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()[:24]


def _store(cache: cache_lib.ResponseCache, backend: base.Backend, key: str,
           meta: tuple[str, str, int, str] | None, resp: base.MLLMResponse,
           price_factor: float) -> float:
  """Stores one batch answer; parsed now if its request is known, else at first use."""
  answers, defects, version = [], {}, "unparsed"
  kind, mode, num_agents, scenario_id = meta or ("", "", 0, "")
  if meta is not None:
    parsed, counted = parse.parse_response(kind, mode, resp.text, num_agents)
    answers, defects, version = parsed, dict(counted), parse.PARSER_VERSION
    if resp.finish_reason == base.FINISH_SAFETY:
      defects["blocked"] = defects.get("blocked", 0) + 1
    elif resp.finish_reason == base.FINISH_MAX_TOKENS:
      defects["truncated"] = defects.get("truncated", 0) + 1
  cost = backend.cost(resp.usage) * price_factor
  cache.put(cache_lib.CachedAnswer(
      key=key, text=resp.text, answers=answers, defects=defects, parser_version=version,
      usage=resp.usage, cost=cost, model_version=resp.model_version,
      finish_reason=resp.finish_reason, block_reason=resp.block_reason, backend=backend.name,
      model=backend.model, kind=kind, mode=mode, scenario_id=scenario_id))
  return cost


def request_bytes(req: base.MLLMRequest) -> int:
  """Approximate payload of one request in a job (images are sent base64-encoded)."""
  return len(req.prompt.encode()) + sum(len(b) for b in req.images) * 4 // 3 + 512


def _chunks(items, max_requests: int, max_bytes: int):
  chunk, size = [], 0
  for key, req in items:
    n = request_bytes(req)
    if chunk and (len(chunk) >= max_requests or size + n > max_bytes):
      yield chunk
      chunk, size = [], 0
    chunk.append((key, req))
    size += n
  if chunk:
    yield chunk


class BatchRunner:
  """resume() open jobs, submit() cache misses in jobs of `max_requests_per_job`, wait()."""

  def __init__(self, backend: base.Backend, cache: cache_lib.ResponseCache, c,
               client: BatchClient | None = None, log: Callable[[str], None] = print):
    self.backend, self.cache, self.b, self.log = backend, cache, c.batch, log
    self.client = client or batch_client_for(backend)
    self.report = BatchReport()
    self._meta: dict[str, tuple[str, str, int, str]] = {}  # key -> what parsing needs

  def covered(self) -> set[str]:
    """Keys some unfinished job will answer."""
    return {k for _, _, keys, _ in self.cache.open_batch_jobs(self.backend.name,
                                                              self.backend.model) for k in keys}

  async def resume(self) -> None:
    for display, name, _, _ in self.cache.open_batch_jobs(self.backend.name, self.backend.model):
      if name:
        self.report.jobs_resumed += 1
        continue
      # Cut short between "intent stored" and "name stored": the job may exist remotely.
      found = await self.client.find(display)
      if found is None:
        self.cache.set_batch_job_state(display, "FAILED")  # never created: re-submitted
      else:
        self.cache.set_batch_job_name(display, found)
        self.report.jobs_resumed += 1

  async def submit(self, items: Sequence[tuple[str, base.MLLMRequest]]) -> None:
    for key, req in items:
      self._meta[key] = (req.kind, req.mode, req.num_agents, req.scenario_id)
    for chunk in _chunks(items, max(1, self.b.max_requests_per_job), self.client.max_job_bytes):
      display = display_name([k for k, _ in chunk])
      self.cache.add_batch_job(display, self.backend.name, self.backend.model,
                               [k for k, _ in chunk])
      name = await self.client.find(display) if self.b.look_up_before_create else None
      name = name or await self.client.create(display, chunk)
      self.cache.set_batch_job_name(display, name)  # stored before any polling
      self.report.jobs_created += 1
      self.log(f"batch job {name}: {len(chunk)} requests")

  async def wait(self) -> bool:
    """Polls every open job to its end and stores the answers; False if max_wait_s ran out."""
    deadline = time.monotonic() + self.b.max_wait_s if self.b.max_wait_s else None
    while True:
      for display, name, _, _ in self.cache.open_batch_jobs(self.backend.name,
                                                            self.backend.model):
        state = await self.client.state(name)
        if state == RUNNING:
          continue
        if state == SUCCEEDED:
          for key, resp in (await self.client.results(name)).items():
            if isinstance(resp, str):
              self.cache.record_failure(key, self.backend.name, self.backend.model, "", None,
                                        resp)
              self.report.errors += 1
            elif self.cache.get(key) is None:
              self.report.cost += _store(self.cache, self.backend, key, self._meta.get(key),
                                         resp, self.b.price_factor)
              self.report.answered += 1
        else:
          self.report.jobs_failed += 1
          self.log(f"batch job {name} ended {state}: its requests go to the online pass")
        self.cache.set_batch_job_state(display, "DONE" if state == SUCCEEDED else "FAILED")
      if not self.cache.open_batch_jobs(self.backend.name, self.backend.model):
        return True
      if deadline is not None and time.monotonic() > deadline:
        self.log("batch jobs still running: re-run the same command later to collect them")
        return False
      await asyncio.sleep(self.b.poll_s)
