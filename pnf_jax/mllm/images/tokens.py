"""How many input tokens an image costs, by each provider's published rule.

- gemini: 258 tokens when both sides are at most 384 px; larger images are tiled into
  768 x 768 tiles of 258 tokens each.
- openai (high detail): fit into 2048 x 2048, then scale the shorter side down to 768;
  85 tokens plus 170 per 512 x 512 tile.
- qwen2_vl (vLLM / Ollama serving Qwen2-VL, Qwen2.5-VL): one token per 28 x 28 pixels after
  rounding each side to a multiple of 28.
- fixed: `tokens_per_image` for every image (a provider whose rule is unknown).
"""

from __future__ import annotations

import math

RULES = ("gemini", "openai", "qwen2_vl", "fixed")
_BACKEND_RULES = {"gemini": "gemini", "openai": "openai"}


def rule_for(rule: str, backend: str) -> str:
  """The rule of `estimate.image_token_rule` ("auto": the backend's own, else fixed)."""
  if rule == "auto":
    return _BACKEND_RULES.get(backend, "fixed")
  if rule not in RULES:
    raise ValueError(f"mllm.estimate.image_token_rule must be auto or one of {RULES}, got "
                     f"{rule!r}")
  return rule


def image_tokens(rule: str, width: int, height: int, tokens_per_image: int = 258) -> int:
  """Input tokens of one width x height image under `rule` (one of RULES)."""
  if rule == "gemini":
    if width <= 384 and height <= 384:
      return 258
    return 258 * math.ceil(width / 768) * math.ceil(height / 768)
  if rule == "openai":
    scale = min(1.0, 2048 / max(width, height))
    w, h = width * scale, height * scale
    scale = min(1.0, 768 / min(w, h))
    w, h = w * scale, h * scale
    return 85 + 170 * math.ceil(w / 512) * math.ceil(h / 512)
  if rule == "qwen2_vl":
    return max(1, round(width / 28)) * max(1, round(height / 28))
  if rule == "fixed":
    return int(tokens_per_image)
  raise ValueError(f"unknown image token rule {rule!r}; known: {RULES}")
