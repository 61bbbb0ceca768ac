"""Run: `annotate(shards, sidecar_dir, config)`, the precompute's worker pool and its output.

See the package docstring for the flow; tools/annotate.py is a thin wrapper.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import os
import random
import signal
import sys
import threading
import time
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from pnf_jax.data import sidecar, womd_spec
from pnf_jax.mllm import batch_api, encode, manifest, parse, prompts, retry, vocab
from pnf_jax.mllm import cache as cache_lib
from pnf_jax.mllm.annotate.plan import PlannedRequest, estimate_tokens, plan_requests
from pnf_jax.mllm.annotate.report import SIMULATED_LABEL, Report
from pnf_jax.mllm.annotate.select import ScenarioArrays, read_shard_arrays
from pnf_jax.mllm.backends import base, factory, replay
from pnf_jax.mllm.images import create as images_lib
from pnf_jax.mllm.images.source import ImageSource, NoImages


@dataclasses.dataclass
class _Shard:
  path: str
  arrays: ScenarioArrays
  planned: list[PlannedRequest]
  results: dict[int, cache_lib.CachedAnswer] = dataclasses.field(default_factory=dict)
  remaining: int = 0
  failed: int = 0
  incomplete: bool = False
  defects: collections.Counter = dataclasses.field(default_factory=collections.Counter)


class _Stop:
  def __init__(self):
    self.reason = ""

  def set(self, reason: str) -> None:
    if not self.reason:
      self.reason = reason


def _defects_for(resp_text: str | None, finish: str, kind: str, mode: str, n: int
                 ) -> tuple[list[dict[str, str]], dict[str, int]]:
  answers, defects = parse.parse_response(kind, mode, resp_text, n)
  if finish == base.FINISH_SAFETY:
    defects["blocked"] += 1
  elif finish == base.FINISH_MAX_TOKENS:
    defects["truncated"] += 1
  return answers, dict(defects)


def _label(backend: base.Backend) -> str:
  if not backend.simulated:
    return ""
  if getattr(getattr(backend, "original", backend), "oracle", False):
    return f"{SIMULATED_LABEL}; ORACLE: the intentions are read from the simulated future"
  return SIMULATED_LABEL


def _settings(c, backend: base.Backend) -> dict[str, Any]:
  return {"vocab_version": vocab.VOCAB_VERSION, "agent_multihot_dim": vocab.AGENT_MULTIHOT_DIM,
          "scene_multihot_dim": vocab.SCENE_MULTIHOT_DIM, "prompt_version": prompts.PROMPT_VERSION,
          "backend": backend.original.name if hasattr(backend, "original") else backend.name,
          "model": backend.model, "params": backend.params, "simulated": backend.simulated,
          "label": _label(backend), "mode": c.mode,
          "time_offset_s": int(c.time_offset_s), "num_context_agents": c.num_context_agents,
          "max_agents_per_request": c.max_agents_per_request,
          "agent_classes": list(vocab.check_agent_classes(c.agent_classes)),
          **images_lib.image_settings(c)}


class Annotator:
  """Runs the precompute over shards. See the module docstring."""

  def __init__(self, backend: base.Backend, cache: cache_lib.ResponseCache, c,
               sidecar_dir: str, images: ImageSource | None = None):
    self.backend, self.cache, self.c = backend, cache, c
    self.sidecar_dir = sidecar_dir
    self.images = images or NoImages()
    self.policy = retry.RetryPolicy.from_config(c.retry)
    self.report = Report(backend=backend.name, model=backend.model, simulated=backend.simulated)
    self._stats = retry.AttemptStats()
    self._defects: collections.Counter = collections.Counter()
    self._manifest_shards: dict[str, Any] = {}
    self._lock = threading.Lock()

  def _check_manifest(self) -> None:
    m = manifest.read_manifest(self.sidecar_dir)
    if m is None:
      return
    want = _settings(self.c, self.backend)
    diff = {k: (m.get(k), v) for k, v in want.items() if m.get(k) != v}
    if diff:
      raise ValueError(f"{self.sidecar_dir} holds sidecars made with other settings "
                       f"{ {k: a for k, (a, _) in diff.items()} }; this run uses "
                       f"{ {k: b for k, (_, b) in diff.items()} }: use another --sidecar_dir")
    self._manifest_shards = dict(m.get("shards", {}))

  def _write_manifest(self) -> None:
    info = _settings(self.c, self.backend)
    info["shards"] = self._manifest_shards
    info["defects"] = dict(sum((collections.Counter(s.get("defects", {}))
                                for s in self._manifest_shards.values()), collections.Counter()))
    manifest.write_manifest(self.sidecar_dir, info)

  def _use(self, st: _Shard, i: int, a: cache_lib.CachedAnswer) -> None:
    if a.parser_version != parse.PARSER_VERSION:  # a parser change: re-parse the raw text
      req = st.planned[i].request
      a.answers, a.defects = _defects_for(a.text, a.finish_reason, req.kind, req.mode,
                                          req.num_agents)
      a.parser_version = parse.PARSER_VERSION
      self.cache.update_parse(a.key, a.answers, a.defects, a.parser_version)
    st.results[i] = a
    st.defects.update(a.defects)
    self._defects.update(a.defects)
    self.report.responses += 1
    self.report.responses_with_defects += bool(a.defects)

  def _finalize(self, st: _Shard) -> None:
    a = st.arrays
    agent = np.zeros((len(a), womd_spec.NUM_AGENTS, vocab.AGENT_MULTIHOT_DIM), np.float32)
    scene = np.zeros((len(a), vocab.SCENE_MULTIHOT_DIM), np.float32)
    for i, p in enumerate(st.planned):
      ans = st.results.get(i)
      if ans is None:
        continue  # failed for good: stays zero ("never answered")
      if p.request.kind == prompts.KIND_SCENE:
        scene[p.record] = encode.encode_scene(ans.answers[0])
      else:
        encode.encode_agents_into(agent[p.record], p.request.agent_slots, p.request.kind,
                                  ans.answers)
    sidecar.write_shard(sidecar.sidecar_path(st.path, self.sidecar_dir), a.scenario_ids, agent,
                        scene)
    self.backend.release_shard(st.path)
    with self._lock:  # two shards may finish at once (finalize runs in worker threads)
      self._manifest_shards[os.path.basename(st.path)] = {
          "records": len(a), "requests": len(st.planned), "failed": st.failed,
          "defects": dict(st.defects)}
      self._write_manifest()
      self.report.shards_written += 1

  def _load(self, path: str, dry_run: bool) -> _Shard:
    arrays = read_shard_arrays(path, int(self.c.time_offset_s))
    if not dry_run:
      self.backend.prepare_shard(path, arrays.scenario_ids)
    planned = plan_requests(path, arrays, self.c, self.images)
    for p in planned:
      p.key = cache_lib.request_key(self.backend.identity(), p.request,
                                    self.backend.request_identity(p.request))
    return _Shard(path, arrays, planned)

  async def _answer(self, st: _Shard, i: int) -> cache_lib.CachedAnswer:
    p = st.planned[i]
    req = p.request
    t0 = time.perf_counter()
    attempts_before = self._stats.attempts
    resp = await retry.call_with_retry(
        lambda: self.backend.generate(req), self.policy, self.limiter, self._stats,
        tokens=sum(estimate_tokens(req, self.c)), rng=self._rng,
        what=f"{req.kind} request of {req.scenario_id}")
    answers, defects = _defects_for(resp.text, resp.finish_reason, req.kind, req.mode,
                                    req.num_agents)
    cost = self.backend.cost(resp.usage)
    a = cache_lib.CachedAnswer(
        key=p.key, text=resp.text, answers=answers, defects=defects,
        parser_version=parse.PARSER_VERSION, usage=resp.usage, cost=cost,
        latency_s=time.perf_counter() - t0, model_version=resp.model_version,
        finish_reason=resp.finish_reason, block_reason=resp.block_reason,
        attempts=self._stats.attempts - attempts_before, backend=self.backend.name,
        model=self.backend.model, kind=req.kind, mode=req.mode, scenario_id=req.scenario_id)
    if self.cache.put(a):
      self.report.answered += 1
    else:
      self.report.duplicates += 1
    self.report.cost += cost
    self.report.input_tokens += resp.usage.input_tokens
    self.report.output_tokens += resp.usage.output_tokens + resp.usage.thought_tokens
    return a

  async def _worker(self, queue: asyncio.Queue, stop: _Stop, pbar) -> None:
    while True:
      item = await queue.get()
      if item is None:
        return
      st, i = item
      key = st.planned[i].key
      if stop.reason:
        for w_st, _ in self._waiters.pop(key, []):
          w_st.incomplete = True
        continue
      answer = None
      try:
        answer = await self._answer(st, i)
      except (retry.QuotaExhausted, retry.JobFatal) as e:
        stop.set(f"{type(e).__name__}: {e}")
        for w_st, _ in self._waiters.pop(key, []):
          w_st.incomplete = True
        continue
      except retry.RequestFailed as e:
        p = st.planned[i]
        self.cache.record_failure(p.key, self.backend.name, self.backend.model,
                                  p.request.scenario_id, e.status, str(e))
        self.report.failed += 1
      except Exception as e:  # a bug or bad set-up (e.g. no API key): drain, then re-raise
        self._error = self._error or e
        stop.set(f"error: {type(e).__name__}: {e}")
        for w_st, _ in self._waiters.pop(key, []):
          w_st.incomplete = True
        continue
      # Every planned request with this key (identical content) shares the one answer.
      for w_st, w_i in self._waiters.pop(key, []):
        if answer is None:
          w_st.failed += 1
        else:
          self._use(w_st, w_i, answer)
        w_st.remaining -= 1
        self._tick(pbar)
        if w_st.remaining == 0 and not w_st.incomplete:
          await asyncio.to_thread(self._finalize, w_st)

  def _tick(self, pbar, n: int = 1) -> None:
    if pbar is None:
      return
    pbar.update(n)
    if pbar.n % 50 == 0 or n > 1:
      pbar.set_postfix(cost=f"${self.report.cost:.2f}", hits=self.report.cache_hits,
                       failed=self.report.failed, refresh=False)

  async def run_async(self, shards: Sequence[str], dry_run: bool = False) -> Report:
    self._check_manifest()
    c = self.c
    self.limiter = retry.RateLimiter(c.requests_per_minute, c.tokens_per_minute)
    self._rng = random.Random()
    self._waiters: dict[str, list[tuple[_Shard, int]]] = {}
    self._error: Exception | None = None
    stop = _Stop()
    if not self.backend.simulated and isinstance(self.images, NoImages):
      print("warning: no image source: a real model sees text only, and identical prompts "
            "(e.g. every scene's SC prompt) share one cached answer", file=sys.stderr)
    queue: asyncio.Queue = asyncio.Queue(maxsize=max(4 * c.concurrency, 64))
    pbar = None
    if c.progress and not dry_run:
      pbar = tqdm(total=0, unit="req", desc="annotate" + (" [SIMULATED]" if
                                                            self.backend.simulated else ""))
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
      try:  # first signal: drain in-flight requests and stop; a second one kills
        loop.add_signal_handler(sig, self._on_signal, stop, loop, sig)
        installed.append(sig)
      except (NotImplementedError, RuntimeError, ValueError):
        pass
    workers = [asyncio.create_task(self._worker(queue, stop, pbar))
               for _ in range(0 if dry_run else c.concurrency)]
    est_cost_each = 0.0
    nxt = None
    try:
      # The next shard is read and planned while the workers answer the current one.
      nxt = (asyncio.ensure_future(asyncio.to_thread(self._load, shards[0], dry_run))
             if shards else None)
      for n, path in enumerate(shards):
        st = await nxt
        nxt = (asyncio.ensure_future(asyncio.to_thread(self._load, shards[n + 1], dry_run))
               if n + 1 < len(shards) and not stop.reason else None)
        if stop.reason:
          break
        self.report.shards += 1
        self.report.records += len(st.arrays)
        self.report.requests_planned += len(st.planned)
        if not isinstance(self.images, NoImages):
          self.report.requests_without_images += sum(not p.request.images for p in st.planned)
        hits = self.cache.get_many([p.key for p in st.planned])
        misses = [i for i, p in enumerate(st.planned) if p.key not in hits]
        for i, p in enumerate(st.planned):
          if p.key in hits:
            self._use(st, i, hits[p.key])
        self.report.cache_hits += len(st.planned) - len(misses)
        if dry_run:
          for i in misses:
            ti, to = estimate_tokens(st.planned[i].request, c)
            self.report.estimated_input_tokens += ti
            self.report.estimated_output_tokens += to
          continue
        if pbar is not None:
          pbar.total += len(st.planned)
          self._tick(pbar, len(st.planned) - len(misses))
        st.remaining = len(misses)
        if not misses:
          await asyncio.to_thread(self._finalize, st)
          continue
        for i in misses:
          if c.max_cost and self.report.cost + est_cost_each * queue.qsize() >= c.max_cost:
            stop.set(f"cost ceiling: ${self.report.cost:.2f} of max_cost ${c.max_cost:.2f} "
                     "spent; re-run with a higher --mllm.max_cost to continue")
          if stop.reason:
            st.incomplete = True
            break
          if not est_cost_each:
            ti, to = estimate_tokens(st.planned[i].request, c)
            est_cost_each = self.backend.cost(base.Usage(ti, to))
          key = st.planned[i].key
          if key in self._waiters:  # same content already queued: wait for its answer
            self._waiters[key].append((st, i))
            continue
          self._waiters[key] = [(st, i)]
          await queue.put((st, i))
    finally:
      if nxt is not None and not nxt.done():
        await asyncio.wait([nxt])  # a shard read that was under way when we stopped
      for _ in workers:
        await queue.put(None)
      await asyncio.gather(*workers)
      for sig in installed:
        loop.remove_signal_handler(sig)
      if pbar is not None:
        pbar.close()
      await self.backend.aclose()
    if self._error is not None:
      raise self._error
    self._finish(dry_run, stop)
    return self.report

  def _on_signal(self, stop: _Stop, loop, sig) -> None:
    stop.set(f"interrupted by signal {sig.name}: in-flight requests were finished")
    loop.remove_signal_handler(sig)  # a second signal takes the default action

  def _finish(self, dry_run: bool, stop: _Stop) -> None:
    r = self.report
    r.dry_run = dry_run
    r.stopped = stop.reason
    # A replay sends nothing: its cache misses are failures, not requests.
    r.requests_made = 0 if self.backend.name == "replay" else self._stats.attempts
    r.retries = self._stats.retries
    r.rate_limited = self._stats.rate_limited
    r.errors = dict(self._stats.errors)
    r.defects = dict(self._defects)
    r.shards_incomplete = 0 if dry_run else r.shards - r.shards_written
    if dry_run:  # config prices: a simulated dry run estimates what a real model would cost
      pricing = base.Pricing(self.c.pricing.input_per_mtok, self.c.pricing.output_per_mtok)
      r.estimated_cost = pricing.cost(base.Usage(r.estimated_input_tokens,
                                                 r.estimated_output_tokens))

  def run(self, shards: Sequence[str], dry_run: bool = False) -> Report:
    t0 = time.perf_counter()
    report = asyncio.run(self.run_async(shards, dry_run))
    report.seconds = time.perf_counter() - t0
    return report


async def _batch_pass(annotator: Annotator, shards: Sequence[str]):
  """Submits every cache miss to batch jobs (resuming open ones) and waits for them."""
  backend, cache, c = annotator.backend, annotator.cache, annotator.c
  runner = batch_api.BatchRunner(backend, cache, c)
  try:
    await runner.resume()
    skip = runner.covered()
    pending: list[tuple[str, base.MLLMRequest]] = []
    for path in shards:
      st = await asyncio.to_thread(annotator._load, path, True)
      hits = cache.get_many([p.key for p in st.planned])
      for p in st.planned:
        if p.key not in hits and p.key not in skip:
          skip.add(p.key)
          pending.append((p.key, p.request))
      if len(pending) >= c.batch.max_requests_per_job:
        await runner.submit(pending)
        pending = []
    if pending:
      await runner.submit(pending)
    done = await runner.wait()
  finally:
    await backend.aclose()
  return dataclasses.asdict(runner.report), done


def annotate(shards: Sequence[str], sidecar_dir: str, c, *, dry_run: bool = False,
             images: ImageSource | None = None, backend: base.Backend | None = None) -> Report:
  """Library entry point (tools/annotate.py is a thin wrapper)."""
  if os.path.exists(sidecar_dir) and not os.path.isdir(sidecar_dir):
    raise NotADirectoryError(f"--sidecar_dir={sidecar_dir} is a file, not a folder")
  backend = backend or factory.create_backend(c)
  images = images or images_lib.create_image_source(c)
  path = c.cache_path or os.path.join(sidecar_dir, "mllm_cache.sqlite")
  with cache_lib.ResponseCache(path) as cache:
    batch = {}
    if c.batch.enabled and not dry_run:
      first = Annotator(backend, cache, c, sidecar_dir, images)
      first._check_manifest()
      batch, done = asyncio.run(_batch_pass(first, shards))
      if not done:
        report = first.report
        report.batch, report.stopped = batch, "batch jobs still running: re-run to collect them"
        report.shards, report.shards_incomplete = len(shards), len(shards)
        return report
      if not c.batch.online_fallback:
        backend = replay.ReplayBackend(backend)  # what the jobs left unanswered stays zero
    report = Annotator(backend, cache, c, sidecar_dir, images).run(shards, dry_run)
    report.batch = batch
    return report
