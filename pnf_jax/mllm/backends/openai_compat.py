"""OpenAI-compatible chat completions through the openai SDK: OpenAI, vLLM, Ollama.

`base_url` selects the server (vLLM/Ollama serve Qwen2-VL / Qwen2.5-VL behind
`/v1/chat/completions`); the key comes from the environment (OPENAI_API_KEY, or the variable
config.mllm.api_key_env names; local servers accept any non-empty key). SDK retries are off
(max_retries=0): `pnf_jax.mllm.retry` owns retrying. JSON mode uses
`response_format={"type": "json_schema", ...}` (strict); answers are validated client-side by
the parser anyway.
"""

from __future__ import annotations

import base64
import json
import os
from typing import Any

from pnf_jax.mllm import prompts
from pnf_jax.mllm.backends import base
from pnf_jax.mllm.images import codec


class OpenAICompatBackend(base.Backend):
  name = "openai"

  def __init__(self, model: str, *, base_url: str = "", api_key_env: str = "",
               timeout_s: float = 120.0, temperature: float = 0.0,
               max_output_tokens: int = 2048, pricing: base.Pricing = base.Pricing()):
    if not model:
      raise ValueError("config.mllm.model must name the served model id")
    super().__init__(model, {"temperature": temperature, "max_output_tokens": max_output_tokens},
                     pricing)
    self.base_url = base_url or os.environ.get("OPENAI_BASE_URL", "")
    self.key_env = api_key_env or "OPENAI_API_KEY"
    self.timeout_s = timeout_s
    self._client = None

  def _get_client(self):
    if self._client is None:
      import openai  # pylint: disable=g-import-not-at-top
      key = os.environ.get(self.key_env)
      if not key:
        raise ValueError(f"no API key: set {self.key_env} in the environment (any non-empty "
                         "value for a local vLLM/Ollama server)")
      self._client = openai.AsyncOpenAI(api_key=key, base_url=self.base_url or None,
                                        max_retries=0, timeout=self.timeout_s)
    return self._client

  def _body(self, request: base.MLLMRequest) -> dict[str, Any]:
    content: list[dict[str, Any]] = [
        {"type": "image_url",
         "image_url": {"url": f"data:{codec.mime_type(b)};base64,"
                                       + base64.b64encode(b).decode()}}
        for b in request.images]
    content.append({"type": "text", "text": request.prompt})
    body: dict[str, Any] = {"model": self.model, "messages": [{"role": "user", "content": content}],
                            "temperature": self.params["temperature"],
                            "max_tokens": self.params["max_output_tokens"]}
    if request.mode == prompts.MODE_JSON and request.schema is not None:
      body["response_format"] = {"type": "json_schema", "json_schema": {
          "name": f"pnf_{request.kind}", "strict": True, "schema": request.schema}}
    return body

  async def generate(self, request: base.MLLMRequest) -> base.MLLMResponse:
    import openai  # pylint: disable=g-import-not-at-top
    client = self._get_client()
    try:
      r = await client.chat.completions.create(**self._body(request))
    except openai.APITimeoutError as e:
      raise TimeoutError(f"openai {self.model}: timeout") from e
    except openai.APIStatusError as e:
      try:
        body = e.response.json()
      except Exception:  # a non-JSON error page
        body = e.response.text[:500]
      raise base.classify_http_error(e.status_code, body, e.response.headers.get("retry-after"),
                                     f"openai {self.model}") from e
    except openai.APIConnectionError as e:
      raise ConnectionError(f"openai {self.model}: {e}") from e
    except (openai.APIResponseValidationError, json.JSONDecodeError, ValueError) as e:
      raise base.BackendError(f"openai {self.model}: malformed response ({e})",
                              retryable=True) from e
    return _to_response(r)

  async def aclose(self) -> None:
    if self._client is not None:
      await self._client.close()
      self._client = None


def _to_response(r) -> base.MLLMResponse:
  if isinstance(r, str) or not getattr(r, "choices", None):
    raise base.BackendError(f"openai: malformed response ({str(r)[:200]!r})", retryable=True)
  c = r.choices[0]
  u = r.usage
  usage = base.Usage(input_tokens=(u.prompt_tokens or 0) if u else 0,
                     output_tokens=(u.completion_tokens or 0) if u else 0)
  finish = {"stop": base.FINISH_STOP, "length": base.FINISH_MAX_TOKENS,
            "content_filter": base.FINISH_SAFETY}.get(c.finish_reason or "stop",
                                                      base.FINISH_OTHER)
  msg = c.message
  text = msg.content if msg is not None else None
  refusal = getattr(msg, "refusal", None) if msg is not None else None
  return base.MLLMResponse(text=text, usage=usage, model_version=r.model or "",
                           finish_reason=base.FINISH_SAFETY if refusal else finish,
                           block_reason=refusal or ("content_filter" if finish == base.FINISH_SAFETY
                                                    else ""))
