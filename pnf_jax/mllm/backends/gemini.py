"""Gemini through the google-genai SDK (async client, SDK retries off, explicit timeout).

The API key comes only from the environment (GOOGLE_API_KEY wins over GEMINI_API_KEY, or the
variable config.mllm.api_key_env names); it is never logged or stored. The model id is a
config value (the paper's Gemini 1.5 models are retired); the answer records the
`modelVersion` the API reports. Safety blocks and MAX_TOKENS are responses, not errors.
"""

from __future__ import annotations

import json
import os
from typing import Any

from pnf_jax.mllm import prompts
from pnf_jax.mllm.backends import base
from pnf_jax.mllm.images import codec

DEFAULT_KEY_ENVS = ("GOOGLE_API_KEY", "GEMINI_API_KEY")


def api_key_from_env(names: tuple[str, ...]) -> str:
  for n in names:
    if os.environ.get(n):
      return os.environ[n]
  raise ValueError(f"no API key: set one of {', '.join(names)} in the environment "
                   "(keys are read from the environment only)")


class GeminiBackend(base.Backend):
  name = "gemini"

  def __init__(self, model: str, *, base_url: str = "", api_version: str = "v1",
               api_key_env: str = "", timeout_s: float = 120.0, temperature: float = 0.0,
               max_output_tokens: int = 2048, pricing: base.Pricing = base.Pricing()):
    if not model:
      raise ValueError("config.mllm.model must name a Gemini model id (e.g. a current Flash "
                       "model); the paper's Gemini 1.5 models are retired")
    super().__init__(model, {"temperature": temperature, "max_output_tokens": max_output_tokens},
                     pricing)
    self.base_url = base_url or os.environ.get("GOOGLE_GEMINI_BASE_URL", "")
    self.api_version = api_version
    self.key_envs = (api_key_env,) if api_key_env else DEFAULT_KEY_ENVS
    self.timeout_s = timeout_s
    self._client = None  # created on first use (a replay never needs a key)

  def _aio(self):
    if self._client is None:
      from google import genai  # pylint: disable=g-import-not-at-top
      from google.genai import types  # pylint: disable=g-import-not-at-top
      opts = types.HttpOptions(api_version=self.api_version,
                               timeout=int(self.timeout_s * 1000), retry_options=None)
      if self.base_url:
        opts.base_url = self.base_url
      # Keep the client referenced: a collected client closes its transport.
      self._client = genai.Client(api_key=api_key_from_env(self.key_envs), http_options=opts)
    return self._client.aio

  def _config(self, request: base.MLLMRequest):
    from google.genai import types  # pylint: disable=g-import-not-at-top
    kw: dict[str, Any] = dict(temperature=self.params["temperature"],
                              max_output_tokens=self.params["max_output_tokens"])
    if request.mode == prompts.MODE_JSON and request.schema is not None:
      kw.update(response_mime_type="application/json", response_json_schema=request.schema)
    return types.GenerateContentConfig(**kw)

  async def generate(self, request: base.MLLMRequest) -> base.MLLMResponse:
    from google.genai import errors, types  # pylint: disable=g-import-not-at-top
    contents: list[Any] = [types.Part.from_bytes(data=b, mime_type=codec.mime_type(b))
                           for b in request.images]
    contents.append(request.prompt)
    aio = self._aio()
    try:
      r = await aio.models.generate_content(model=self.model, contents=contents,
                                            config=self._config(request))
    except errors.APIError as e:
      headers = getattr(getattr(e, "response", None), "headers", None) or {}
      raise base.classify_http_error(e.code, e.details, headers.get("retry-after"),
                                     f"gemini {self.model}") from e
    except (json.JSONDecodeError, ValueError, KeyError, TypeError) as e:
      # A 200 whose body is not the documented JSON: transient on the server's side.
      raise base.BackendError(f"gemini {self.model}: malformed response ({e})", status=None,
                              retryable=True) from e
    return _to_response(r)

  async def aclose(self) -> None:
    if self._client is not None:
      try:
        await self._client.aio.aclose()
      except Exception:  # closing is best effort
        pass
      self._client = None


def _to_response(r) -> base.MLLMResponse:
  u = r.usage_metadata
  usage = base.Usage(
      input_tokens=(u.prompt_token_count or 0) if u else 0,
      output_tokens=(u.candidates_token_count or 0) if u else 0,
      thought_tokens=(u.thoughts_token_count or 0) if u else 0,
      cached_tokens=(u.cached_content_token_count or 0) if u else 0)
  block = ""
  if r.prompt_feedback is not None and r.prompt_feedback.block_reason is not None:
    block = str(getattr(r.prompt_feedback.block_reason, "value", r.prompt_feedback.block_reason))
  text, finish = None, base.FINISH_OTHER
  if r.candidates:
    c = r.candidates[0]
    reason = str(getattr(c.finish_reason, "value", c.finish_reason or "STOP"))
    finish = {"STOP": base.FINISH_STOP, "MAX_TOKENS": base.FINISH_MAX_TOKENS}.get(
        reason, base.FINISH_SAFETY if "SAFETY" in reason or reason in (
            "BLOCKLIST", "PROHIBITED_CONTENT", "SPII", "RECITATION") else base.FINISH_OTHER)
    if c.content is not None and c.content.parts:
      pieces = [p.text for p in c.content.parts if p.text and not p.thought]
      text = "".join(pieces) if pieces else None
  if block:
    finish = base.FINISH_SAFETY
  return base.MLLMResponse(text=text, usage=usage, model_version=r.model_version or "",
                           finish_reason=finish, block_reason=block)
