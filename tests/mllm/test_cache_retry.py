"""The cache's content addressing and persistence; the retry policy and the pool limiter."""

import asyncio
import random
import sqlite3
import time

import pytest

from pnf_jax.mllm import cache, retry
from pnf_jax.mllm.backends import base

IDENT = {"backend": "gemini", "model": "m", "params": {"temperature": 0.0}}


def _req(**kw):
  d = dict(kind="scene", mode="table", prompt="p", images=(b"img",))
  d.update(kw)
  return base.MLLMRequest(**d)


def test_key_covers_everything_that_changes_an_answer():
  k = cache.request_key(IDENT, _req())
  assert k == cache.request_key(dict(IDENT), _req(scenario_id="ignored-for-real-backends"))
  changed = [
      cache.request_key({**IDENT, "model": "m2"}, _req()),
      cache.request_key({**IDENT, "params": {"temperature": 0.5}}, _req()),
      cache.request_key(IDENT, _req(prompt="p2")),
      cache.request_key(IDENT, _req(images=(b"img2",))),
      cache.request_key(IDENT, _req(images=())),
      cache.request_key(IDENT, _req(mode="json")),
      cache.request_key(IDENT, _req(schema={"type": "object"})),
      cache.request_key(IDENT, _req(prompt_version="v-next")),
      cache.request_key(IDENT, _req(), {"scenario_id": "a"}),
  ]
  assert len(set(changed + [k])) == len(changed) + 1


def _answer(key, text="t"):
  return cache.CachedAnswer(key=key, text=text, answers=[{"weather": "RAINY"}],
                            defects={"missing_token": 1}, parser_version="p1",
                            usage=base.Usage(10, 5), cost=0.01, model_version="mv")


def test_store_first_wins_and_persists(tmp_path):
  path = str(tmp_path / "c.sqlite")
  with cache.ResponseCache(path) as db:
    assert db.put(_answer("k1"))
    assert not db.put(_answer("k1", text="other"))
    db.record_failure("k2", "gemini", "m", "s", 400, "bad request")
  with cache.ResponseCache(path) as db:  # a new process sees everything committed
    got = db.get("k1")
    assert got.text == "t" and got.answers == [{"weather": "RAINY"}] and got.usage.input_tokens == 10
    assert db.get("k2") is None and db.failures()[0][1] == 400
    assert db.totals()["cost"] == pytest.approx(0.01)
    assert set(db.get_many(["k1", "k1", "nope"])) == {"k1"}
    db.add_batch_job("pnf-1", "gemini", "m", ["k1"])
    assert db.open_batch_jobs("gemini", "m") == [("pnf-1", None, ["k1"], "CREATING")]
    db.set_batch_job_name("pnf-1", "batches/1")
    assert db.open_batch_jobs("gemini", "m") == [("pnf-1", "batches/1", ["k1"], "SUBMITTED")]
    db.set_batch_job_state("pnf-1", "DONE")
    assert db.open_batch_jobs("gemini", "m") == []
  mode = sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0]
  assert mode == "wal"


def test_retry_hints_and_classification():
  e = base.classify_http_error(429, {"error": {"details": [
      {"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": "2.5s"}]}}, None, "x")
  assert e.retryable and e.retry_after_s == 2.5 and not e.per_day_quota
  assert base.classify_http_error(429, {}, "7", "x").retry_after_s == 7.0
  assert base.classify_http_error(503, {}, None, "x").retryable
  for s in (400, 401, 403, 404):
    assert not base.classify_http_error(s, {}, None, "x").retryable
  assert base.classify_http_error(404, {}, None, "x").job_fatal
  assert base.classify_http_error(429, {"error": {"message": "Limit requests per day"}}, None,
                                  "x").per_day_quota
  p = retry.RetryPolicy(base_delay_s=1.0, max_delay_s=4.0, jitter=0.5)
  rng = random.Random(0)
  assert all(0.5 <= p.delay(0, None, rng) <= 1.0 for _ in range(20))
  assert all(2.0 <= p.delay(5, None, rng) <= 4.0 for _ in range(20))
  assert 3.0 <= p.delay(0, 3.0, rng) <= 3.3


def test_long_server_hint_stops_instead_of_sleeping():
  async def fail():
    raise base.BackendError("429", status=429, retryable=True, retry_after_s=3600)
  with pytest.raises(retry.QuotaExhausted, match="3600"):
    asyncio.run(retry.call_with_retry(fail, retry.RetryPolicy(max_retry_after_s=60),
                                      retry.RateLimiter(), retry.AttemptStats()))


def test_limiter_rate_and_pool_pause():
  async def run():
    lim = retry.RateLimiter(requests_per_minute=600)  # 10/s, burst 10
    t0 = time.perf_counter()
    for _ in range(15):
      await lim.acquire()
    first = time.perf_counter() - t0
    lim.pause(0.2)
    assert lim.scale == 0.5
    t1 = time.perf_counter()
    await lim.acquire()
    return first, time.perf_counter() - t1
  first, paused = asyncio.run(run())
  assert 0.35 < first < 2.0  # 10 at once, then 5 more at 10/s
  assert paused >= 0.19
