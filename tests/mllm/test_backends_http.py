"""The real google-genai and openai SDKs against a fake server: retries, stops, blocks, wire."""

import asyncio
import base64
import time

import pytest

from pnf_jax.mllm import parse, prompts, retry
from pnf_jax.mllm.backends import base, gemini, openai_compat
from tests.mllm import fake_llm_server as fake

KEY = "sk-test-SECRET-key-123"
POLICY = retry.RetryPolicy(max_attempts=4, base_delay_s=0.01, max_delay_s=0.05, jitter=0.5,
                           max_retry_after_s=5.0, timeout_s=3.0)
PNG = b"\x89PNG\r\n\x1a\nfake-image"


@pytest.fixture
def server():
  with fake.FakeLLMServer() as s:
    yield s


def _request(mode=prompts.MODE_TABLE):
  rp = prompts.render_sc(mode, "Image 1 is a test image.")
  return base.MLLMRequest(kind="scene", mode=mode, prompt=rp.text, schema=rp.schema,
                          images=(PNG,), scenario_id="s0")


def _gemini(server, monkeypatch, timeout_s=0.5):
  monkeypatch.setenv("GOOGLE_API_KEY", KEY)
  return gemini.GeminiBackend("gemini-fake", base_url=server.url, timeout_s=timeout_s)


def _openai(server, monkeypatch, timeout_s=0.5):
  monkeypatch.setenv("OPENAI_API_KEY", KEY)
  return openai_compat.OpenAICompatBackend("qwen-fake", base_url=server.url + "/v1",
                                           timeout_s=timeout_s)


def _call(backend, request=None):
  stats = retry.AttemptStats()
  limiter = retry.RateLimiter()

  async def go():
    try:
      return await retry.call_with_retry(lambda: backend.generate(request or _request()),
                                         POLICY, limiter, stats)
    finally:
      await backend.aclose()
  t0 = time.perf_counter()
  try:
    return asyncio.run(go()), stats, time.perf_counter() - t0
  except (retry.QuotaExhausted, retry.JobFatal, retry.RequestFailed) as e:
    return e, stats, time.perf_counter() - t0


SC_TEXT = "Logic: wet road.\nFinal answer: <RAINY> <DAY> <RESIDENTIAL> <NO>"


def test_gemini_wire_format_and_answer(server, monkeypatch):
  server.script(fake.gemini_ok(SC_TEXT))
  resp, stats, _ = _call(_gemini(server, monkeypatch), _request(prompts.MODE_JSON))
  assert resp.text == SC_TEXT and resp.model_version == "gemini-fake-001"
  assert resp.usage.input_tokens == 100 and stats.attempts == 1
  (req,) = server.requests
  assert req["path"] == "/v1/models/gemini-fake:generateContent"
  assert req["headers"]["x-goog-api-key"] == KEY
  parts = req["body"]["contents"][0]["parts"]
  assert base64.b64decode(parts[0]["inlineData"]["data"]) == PNG
  assert parts[-1]["text"].startswith("You are a self-driving car")
  gen = req["body"]["generationConfig"]
  assert gen["responseMimeType"] == "application/json"
  assert gen["responseJsonSchema"]["properties"]["weather"]["enum"][0] == "SUNNY"


RETRY_INFO = [{"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": "0.3s"}]


@pytest.mark.parametrize("first,min_wait", [
    (fake.gemini_error(429, status_name="RESOURCE_EXHAUSTED", details=RETRY_INFO), 0.3),
    (fake.gemini_error(429, headers={"Retry-After": "0.2"}), 0.2),
    (fake.gemini_error(500), 0.0), (fake.gemini_error(503), 0.0),
    ({"status": 200, "raw": b'{"candidates": [{"content": '}, 0.0),  # malformed JSON
    ({"delay": 1.0, **fake.gemini_ok("late")}, 0.5),  # client timeout (0.5 s)
])
def test_gemini_retries_then_succeeds(server, monkeypatch, first, min_wait):
  server.script(first, fake.gemini_ok(SC_TEXT))
  resp, stats, seconds = _call(_gemini(server, monkeypatch))
  assert resp.text == SC_TEXT
  assert stats.attempts == 2 and stats.retries == 1
  assert seconds >= min_wait
  if first.get("status") == 429:
    assert stats.rate_limited == 1


@pytest.mark.parametrize("status,error", [(400, retry.RequestFailed), (401, retry.JobFatal),
                                          (403, retry.JobFatal), (404, retry.JobFatal)])
def test_gemini_never_retries_client_errors(server, monkeypatch, status, error):
  server.script(fake.gemini_error(status, "models/gemini-1.5-flash is not found"),
                fake.gemini_ok(SC_TEXT))
  result, stats, _ = _call(_gemini(server, monkeypatch))
  assert isinstance(result, error) and stats.attempts == 1 and len(server.requests) == 1


def test_gemini_per_day_quota_stops(server, monkeypatch):
  details = [{"@type": "type.googleapis.com/google.rpc.QuotaFailure", "violations": [
      {"quotaMetric": "generativelanguage.googleapis.com/generate_requests_per_model_per_day",
       "quotaId": "GenerateRequestsPerDayPerProjectPerModel"}]}] + RETRY_INFO
  server.script(fake.gemini_error(429, status_name="RESOURCE_EXHAUSTED", details=details))
  result, stats, seconds = _call(_gemini(server, monkeypatch))
  assert isinstance(result, retry.QuotaExhausted) and stats.attempts == 1 and seconds < 0.3


def test_gemini_safety_block_and_truncation_are_answers(server, monkeypatch):
  server.script({"status": 200, "body": {"promptFeedback": {"blockReason": "SAFETY"},
                                         "modelVersion": "m"}})
  resp, _, _ = _call(_gemini(server, monkeypatch))
  assert resp.text is None and resp.finish_reason == base.FINISH_SAFETY
  assert resp.block_reason == "SAFETY"
  answers, defects = parse.parse_response("scene", "table", resp.text, 0)
  assert set(answers[0].values()) == {"UNSURE"} and defects["empty_response"] == 1
  server.script(fake.gemini_ok("Logic: it is", finish="SAFETY"))
  resp, _, _ = _call(_gemini(server, monkeypatch))
  assert resp.finish_reason == base.FINISH_SAFETY
  server.script(fake.gemini_ok("Logic: rain.\nFinal answer: <RAINY> <DA", finish="MAX_TOKENS"))
  resp, _, _ = _call(_gemini(server, monkeypatch))
  assert resp.finish_reason == base.FINISH_MAX_TOKENS
  assert parse.parse_sc(resp.text)["weather"] == "RAINY"


def test_gemini_needs_a_key(monkeypatch, server):
  monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
  monkeypatch.delenv("GEMINI_API_KEY", raising=False)
  b = gemini.GeminiBackend("m", base_url=server.url)
  with pytest.raises(ValueError, match="GOOGLE_API_KEY, GEMINI_API_KEY"):
    asyncio.run(b.generate(_request()))


def test_openai_wire_format_and_answer(server, monkeypatch):
  server.script(fake.openai_ok(SC_TEXT))
  resp, stats, _ = _call(_openai(server, monkeypatch), _request(prompts.MODE_JSON))
  assert resp.text == SC_TEXT and resp.model_version == "qwen-fake"
  assert resp.usage.output_tokens == 20 and stats.attempts == 1
  (req,) = server.requests
  assert req["path"] == "/v1/chat/completions"
  assert req["headers"]["authorization"] == f"Bearer {KEY}"
  assert req["headers"]["x-stainless-retry-count"] == "0"
  content = req["body"]["messages"][0]["content"]
  assert content[0]["image_url"]["url"] == "data:image/png;base64," + base64.b64encode(PNG).decode()
  fmt = req["body"]["response_format"]
  assert fmt["type"] == "json_schema" and fmt["json_schema"]["strict"] is True


@pytest.mark.parametrize("first,min_wait", [
    (fake.openai_error(429, "Rate limit reached", headers={"Retry-After": "0.2"}), 0.2),
    (fake.openai_error(500), 0.0), (fake.openai_error(502), 0.0),
    ({"status": 200, "raw": b"{not json"}, 0.0),
    ({"delay": 1.0, **fake.openai_ok("late")}, 0.5),
])
def test_openai_retries_then_succeeds(server, monkeypatch, first, min_wait):
  server.script(first, fake.openai_ok(SC_TEXT))
  resp, stats, seconds = _call(_openai(server, monkeypatch))
  assert resp.text == SC_TEXT and stats.attempts == 2 and seconds >= min_wait


@pytest.mark.parametrize("status,error", [(400, retry.RequestFailed), (401, retry.JobFatal),
                                          (404, retry.JobFatal)])
def test_openai_never_retries_client_errors(server, monkeypatch, status, error):
  server.script(fake.openai_error(status), fake.openai_ok(SC_TEXT))
  result, stats, _ = _call(_openai(server, monkeypatch))
  assert isinstance(result, error) and len(server.requests) == 1


def test_openai_quota_and_filters(server, monkeypatch):
  server.script(fake.openai_error(429, "You exceeded your current quota", "insufficient_quota"))
  result, stats, _ = _call(_openai(server, monkeypatch))
  assert isinstance(result, retry.QuotaExhausted) and stats.attempts == 1
  server.script(fake.openai_ok(None, finish="content_filter"))
  resp, _, _ = _call(_openai(server, monkeypatch))
  assert resp.finish_reason == base.FINISH_SAFETY and resp.text is None
  server.script(fake.openai_ok("Final answer: <SUNNY>", finish="length"))
  resp, _, _ = _call(_openai(server, monkeypatch))
  assert resp.finish_reason == base.FINISH_MAX_TOKENS


def test_gives_up_after_max_attempts(server, monkeypatch):
  server.script(*[fake.openai_error(503)] * 5)
  result, stats, _ = _call(_openai(server, monkeypatch))
  assert isinstance(result, retry.RequestFailed) and stats.attempts == POLICY.max_attempts
  assert "gave up after 4 attempts" in str(result)
