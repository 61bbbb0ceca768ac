"""The one async backend interface: a rendered prompt (+ images) in, text and usage out.

Backends do not retry (SDK retries are switched off): `pnf_jax.mllm.retry` owns the single
retry policy, so every attempt is counted. They raise `BackendError` classified by
`classify_http_error`; safety blocks and truncated answers are not errors but responses
(`finish_reason`), stored like any answer so they are never paid for twice.
"""

from __future__ import annotations

import abc
import dataclasses
import email.utils
import re
import time
from typing import Any

from pnf_jax.mllm import prompts

RETRYABLE_STATUSES = frozenset({408, 429, 500, 502, 503, 504})
JOB_FATAL_STATUSES = frozenset({401, 403, 404})  # a bad key or model id: no request can work

FINISH_STOP, FINISH_MAX_TOKENS, FINISH_SAFETY, FINISH_OTHER = "STOP", "MAX_TOKENS", "SAFETY", "OTHER"


@dataclasses.dataclass(frozen=True)
class MLLMRequest:
  """One request to an MLLM.

  Attributes:
    kind: "vehicle", "pedestrian" (VSA) or "scene" (SC).
    mode: prompts.MODE_TABLE or prompts.MODE_JSON.
    prompt: the rendered prompt text.
    schema: the JSON schema (JSON mode) or None.
    images: PNG bytes, in the order the prompt describes them.
    num_agents: agents asked about (VSA), 0 for a scene.
    scenario_id: the scenario (for the simulated backend and for logs; not sent).
    agent_slots: the agents' slots in the scenario's 128, in prompt order (not sent).
    time_offset_s: k of the latency study: the request uses what was known k s before the
      current step (the prompt and images already reflect it; the simulated backend needs it).
    prompt_version: prompts.PROMPT_VERSION, part of the cache key.
  """
  kind: str
  mode: str
  prompt: str
  schema: dict[str, Any] | None = None
  images: tuple[bytes, ...] = ()
  num_agents: int = 0
  scenario_id: str = ""
  agent_slots: tuple[int, ...] = ()
  time_offset_s: int = 0
  prompt_version: str = prompts.PROMPT_VERSION


@dataclasses.dataclass
class Usage:
  input_tokens: int = 0
  output_tokens: int = 0
  thought_tokens: int = 0
  cached_tokens: int = 0


@dataclasses.dataclass
class MLLMResponse:
  """What a backend answered. `text` may be None (safety block, empty candidate)."""
  text: str | None
  usage: Usage = dataclasses.field(default_factory=Usage)
  model_version: str = ""
  finish_reason: str = FINISH_STOP
  block_reason: str = ""


@dataclasses.dataclass(frozen=True)
class Pricing:
  """USD per million tokens (thought tokens are billed as output)."""
  input_per_mtok: float = 0.0
  output_per_mtok: float = 0.0

  def cost(self, usage: Usage) -> float:
    return (usage.input_tokens * self.input_per_mtok
            + (usage.output_tokens + usage.thought_tokens) * self.output_per_mtok) / 1e6


class BackendError(Exception):
  """A failed attempt. `retryable`: try again later; `job_fatal`: no request can succeed
  (bad key, unknown model); `per_day_quota`: stop the job cleanly until the quota resets."""

  def __init__(self, message: str, *, status: int | None = None, retryable: bool = False,
               retry_after_s: float | None = None, per_day_quota: bool = False,
               job_fatal: bool = False):
    super().__init__(message)
    self.status = status
    self.retryable = retryable
    self.retry_after_s = retry_after_s
    self.per_day_quota = per_day_quota
    self.job_fatal = job_fatal


def parse_retry_after(value: str | None) -> float | None:
  """Seconds from a Retry-After header (delta seconds or an HTTP date)."""
  if not value:
    return None
  try:
    return max(0.0, float(value))
  except ValueError:
    pass
  try:
    return max(0.0, email.utils.parsedate_to_datetime(value).timestamp() - time.time())
  except (TypeError, ValueError, IndexError):
    return None


def parse_duration(value: Any) -> float | None:
  """Seconds from a protobuf Duration string ("1s", "0.5s", "1.2e1s") or a number."""
  if isinstance(value, (int, float)):
    return float(value)
  if isinstance(value, str):
    m = re.fullmatch(r"\s*([0-9.eE+-]+)\s*s\s*", value)
    if m:
      try:
        return float(m.group(1))
      except ValueError:
        return None
  return None


def _walk(value: Any):
  if isinstance(value, dict):
    yield value
    for v in value.values():
      yield from _walk(v)
  elif isinstance(value, list):
    for v in value:
      yield from _walk(v)


def error_hints(body: Any) -> tuple[float | None, bool]:
  """(RetryInfo delay in s, per-day quota?) from a JSON error body (Gemini or OpenAI)."""
  delay, per_day = None, False
  for d in _walk(body):
    if str(d.get("@type", "")).endswith("google.rpc.RetryInfo"):
      delay = parse_duration(d.get("retryDelay")) if delay is None else delay
    quota_id = str(d.get("quotaId", "")) + str(d.get("quota_id", ""))
    if "perday" in quota_id.lower():
      per_day = True
    if d.get("code") == "insufficient_quota" or d.get("type") == "insufficient_quota":
      per_day = True  # OpenAI: billing quota used up; retrying cannot help today
  message = str(body).lower()
  if "requests per day" in message or "tokens per day" in message:
    per_day = True
  return delay, per_day


def classify_http_error(status: int | None, body: Any, retry_after_header: str | None,
                        what: str) -> BackendError:
  """The one mapping from an HTTP error to retry decisions (shared by every backend)."""
  hint_delay, per_day = error_hints(body)
  retry_after = parse_retry_after(retry_after_header)
  if retry_after is None:
    retry_after = hint_delay
  message = f"{what}: HTTP {status}: {str(body)[:300]}"
  if status == 429 and per_day:
    return BackendError(message + " (per-day quota exhausted: stopping)", status=status,
                        per_day_quota=True)
  return BackendError(message, status=status, retryable=status in RETRYABLE_STATUSES,
                      retry_after_s=retry_after, job_fatal=status in JOB_FATAL_STATUSES)


class Backend(abc.ABC):
  """An MLLM endpoint. Subclasses set `name` and implement `generate`."""
  name: str = "base"
  simulated: bool = False

  def __init__(self, model: str, params: dict[str, Any] | None = None,
               pricing: Pricing = Pricing()):
    self.model = model
    self.params = dict(params or {})  # generation parameters: they enter the cache key
    self.pricing = pricing

  def identity(self) -> dict[str, Any]:
    """What, besides the request, determines an answer (the cache key's backend part)."""
    return {"backend": self.name, "model": self.model, "params": self.params}

  def request_identity(self, request: MLLMRequest) -> dict[str, Any]:
    """Per-request key parts beyond prompt and images (only the simulated backend needs it)."""
    del request
    return {}

  def prepare_shard(self, shard_path: str, scenario_ids: list[str]) -> None:
    """Called before a shard's requests are made (the simulated backend loads its truth)."""

  def release_shard(self, shard_path: str) -> None:
    """Called once a shard's requests are all answered."""

  @abc.abstractmethod
  async def generate(self, request: MLLMRequest) -> MLLMResponse:
    """One attempt; raises BackendError on failure."""

  async def aclose(self) -> None:
    """Releases connections."""

  def cost(self, usage: Usage) -> float:
    return self.pricing.cost(usage)
