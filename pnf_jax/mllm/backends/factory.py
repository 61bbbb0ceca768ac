"""`create_backend(config.mllm)`: the one place that maps a config to a backend."""

from __future__ import annotations

from pnf_jax.mllm.backends import base, gemini, openai_compat, replay, simulated

BACKENDS = ("simulated", "gemini", "openai", "replay")


def create_backend(c, name: str | None = None) -> base.Backend:
  name = name or c.backend
  pricing = base.Pricing(c.pricing.input_per_mtok, c.pricing.output_per_mtok)
  if name == "simulated":
    return simulated.SimulatedBackend.from_config(c)
  if name == "gemini":
    return gemini.GeminiBackend(c.model, base_url=c.base_url, api_version=c.api_version,
                                api_key_env=c.api_key_env, timeout_s=c.retry.timeout_s,
                                temperature=c.temperature,
                                max_output_tokens=c.max_output_tokens, pricing=pricing)
  if name == "openai":
    return openai_compat.OpenAICompatBackend(
        c.model, base_url=c.base_url, api_key_env=c.api_key_env, timeout_s=c.retry.timeout_s,
        temperature=c.temperature, max_output_tokens=c.max_output_tokens, pricing=pricing)
  if name == "replay":
    if c.replay_backend == "replay":
      raise ValueError("config.mllm.replay_backend must name the backend that made the answers")
    return replay.ReplayBackend(create_backend(c, c.replay_backend))
  raise ValueError(f"unknown MLLM backend {name!r}; known: {', '.join(BACKENDS)}")
