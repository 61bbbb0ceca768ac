"""Replay: answers only from the cache, for offline re-runs (new parser, new sidecars).

It takes the identity of the backend that made the answers (so cache keys match) and never
calls it: a request the cache lacks fails (counted in the report), nothing goes out.
"""

from __future__ import annotations

from typing import Any

from pnf_jax.mllm.backends import base


class ReplayBackend(base.Backend):
  name = "replay"

  def __init__(self, original: base.Backend):
    super().__init__(original.model, original.params, original.pricing)
    self.original = original
    self.simulated = original.simulated

  def identity(self) -> dict[str, Any]:
    return self.original.identity()

  def request_identity(self, request: base.MLLMRequest) -> dict[str, Any]:
    return self.original.request_identity(request)

  async def generate(self, request: base.MLLMRequest) -> base.MLLMResponse:
    raise base.BackendError(
        f"replay: no cached answer for a {request.kind} request of scenario "
        f"{request.scenario_id!r} (backend {self.original.name}, model {self.model})",
        status=None, retryable=False)
