"""The single retry policy and the pool-wide rate limiter of the precompute.

- Retry 408/429/5xx, timeouts and malformed responses with jittered exponential backoff,
  honouring the server's hint (Retry-After, Gemini's RetryInfo) when it gives one.
- A 429 slows the whole pool: the limiter pauses every worker for the hinted delay and halves
  its request rate, which then recovers additively on successes.
- Never retry 400/401/403/404; a per-day quota stops the job (QuotaExhausted) instead of
  sleeping for hours; 401/403/404 stop it too (JobFatal): no request can succeed.
Delays come from config (tests use milliseconds).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import random
import time
from typing import Awaitable, Callable, TypeVar

from pnf_jax.mllm.backends import base

T = TypeVar("T")


class QuotaExhausted(RuntimeError):
  """A per-day quota (or an exhausted billing quota) was hit: stop now, rerun later."""


class JobFatal(RuntimeError):
  """An error no retry can fix for any request (bad API key, unknown model id)."""


class RequestFailed(RuntimeError):
  """One request failed for good (non-retryable error or attempts used up)."""

  def __init__(self, message: str, status: int | None):
    super().__init__(message)
    self.status = status


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
  max_attempts: int = 6
  base_delay_s: float = 1.0
  max_delay_s: float = 60.0
  jitter: float = 0.5  # each delay is scaled by a uniform factor in [1 - jitter, 1]
  max_retry_after_s: float = 600.0  # a longer server hint is treated as a quota stop
  timeout_s: float = 120.0  # per attempt, enforced here as well as in the SDK

  @classmethod
  def from_config(cls, c) -> "RetryPolicy":
    return cls(max_attempts=c.max_attempts, base_delay_s=c.base_delay_s,
               max_delay_s=c.max_delay_s, jitter=c.jitter,
               max_retry_after_s=c.max_retry_after_s, timeout_s=c.timeout_s)

  def delay(self, attempt: int, hint_s: float | None, rng: random.Random) -> float:
    """Seconds before attempt `attempt + 1` (attempt counts from 0)."""
    if hint_s is not None:
      return hint_s * (1.0 + self.jitter * rng.random() * 0.2)  # honour it, spread a little
    backoff = min(self.max_delay_s, self.base_delay_s * 2.0 ** attempt)
    return backoff * (1.0 - self.jitter * rng.random())


@dataclasses.dataclass
class AttemptStats:
  attempts: int = 0
  retries: int = 0
  errors: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  rate_limited: int = 0


class RateLimiter:
  """Requests-per-minute and tokens-per-minute token buckets shared by all workers.

  0 disables a limit. `pause(seconds)` holds every worker (used on 429); the request rate is
  halved on each 429 and recovers by 5% of the configured rate per success.
  """

  def __init__(self, requests_per_minute: float = 0.0, tokens_per_minute: float = 0.0,
               clock: Callable[[], float] = time.monotonic):
    self.rpm, self.tpm, self.clock = requests_per_minute, tokens_per_minute, clock
    self.scale = 1.0
    now = clock()
    self._req_tokens, self._tok_tokens, self._last = max(1.0, self.rpm / 60.0), self.tpm, now
    self._paused_until = 0.0
    self._lock = asyncio.Lock()

  def _refill(self, now: float) -> None:
    dt = max(0.0, now - self._last)
    self._last = now
    if self.rpm:
      cap = max(1.0, self.rpm * self.scale / 60.0)  # at most ~1 s of burst
      self._req_tokens = min(cap, self._req_tokens + dt * self.rpm * self.scale / 60.0)
    if self.tpm:
      self._tok_tokens = min(self.tpm, self._tok_tokens + dt * self.tpm / 60.0)

  def _wait_time(self, tokens: int) -> float:
    now = self.clock()
    self._refill(now)
    wait = max(0.0, self._paused_until - now)
    if self.rpm and self._req_tokens < 1.0:
      wait = max(wait, (1.0 - self._req_tokens) * 60.0 / (self.rpm * self.scale))
    if self.tpm:
      need = min(tokens, self.tpm)  # a request larger than the bucket waits for a full one
      if self._tok_tokens < need:
        wait = max(wait, (need - self._tok_tokens) * 60.0 / self.tpm)
    return wait

  async def acquire(self, tokens: int = 0) -> None:
    async with self._lock:  # FIFO: one waiter at a time takes the next slot
      while True:
        wait = self._wait_time(tokens)
        if wait <= 0:
          break
        await asyncio.sleep(wait)
      if self.rpm:
        self._req_tokens -= 1.0
      if self.tpm:
        self._tok_tokens -= min(tokens, self.tpm)

  def pause(self, seconds: float) -> None:
    self._paused_until = max(self._paused_until, self.clock() + seconds)
    self.scale = max(0.05, self.scale * 0.5)

  def on_success(self) -> None:
    if self.scale < 1.0:
      self.scale = min(1.0, self.scale + 0.05)

  @property
  def paused_for(self) -> float:
    return max(0.0, self._paused_until - self.clock())


_TIMEOUT_ERRORS: tuple[type[BaseException], ...] = (TimeoutError, asyncio.TimeoutError)


def _transport_errors() -> tuple[type[BaseException], ...]:
  """Connection/timeouts of the HTTP stacks the SDKs use, whichever are installed."""
  out: list[type[BaseException]] = [ConnectionError, OSError]
  for mod in ("httpx", "httpx2"):
    try:
      m = __import__(mod)
      out += [m.TimeoutException, m.TransportError]
    except (ImportError, AttributeError):
      pass
  return tuple(out)


_TRANSPORT_ERRORS = _transport_errors()


async def call_with_retry(attempt_fn: Callable[[], Awaitable[T]], policy: RetryPolicy,
                          limiter: RateLimiter, stats: AttemptStats, *, tokens: int = 0,
                          rng: random.Random | None = None, what: str = "request") -> T:
  """Runs `attempt_fn` under the policy. Raises QuotaExhausted, JobFatal or RequestFailed."""
  rng = rng or random.Random()
  last = "no attempt"
  for attempt in range(policy.max_attempts):
    await limiter.acquire(tokens)
    stats.attempts += 1
    hint = None
    status = None
    try:
      result = await asyncio.wait_for(attempt_fn(), timeout=policy.timeout_s)
      limiter.on_success()
      return result
    except base.BackendError as e:
      status = e.status
      stats.errors[str(e.status)] += 1
      if e.per_day_quota:
        raise QuotaExhausted(str(e)) from e
      if e.job_fatal:
        raise JobFatal(str(e)) from e
      if not e.retryable:
        raise RequestFailed(str(e), e.status) from e
      hint = e.retry_after_s
      if hint is not None and hint > policy.max_retry_after_s:
        raise QuotaExhausted(f"{e} (server asks to wait {hint:.0f} s: stopping)") from e
      if e.status == 429:
        stats.rate_limited += 1
        limiter.pause(hint if hint is not None else policy.delay(attempt, None, rng))
      last = str(e)
    except _TIMEOUT_ERRORS as e:
      stats.errors["timeout"] += 1
      last = f"timeout after {policy.timeout_s} s ({type(e).__name__})"
    except _TRANSPORT_ERRORS as e:
      stats.errors["transport"] += 1
      last = f"{type(e).__name__}: {e}"
    if attempt + 1 < policy.max_attempts:
      stats.retries += 1
      await asyncio.sleep(policy.delay(attempt, hint, rng))
  raise RequestFailed(f"{what}: gave up after {policy.max_attempts} attempts; last: {last}",
                      status)
