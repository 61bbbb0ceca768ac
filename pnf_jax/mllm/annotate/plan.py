"""Plan: the VSA and SC requests of one shard (prompts, images, token estimates)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from pnf_jax.data import frames
from pnf_jax.mllm import prompts, vocab
from pnf_jax.mllm.annotate.select import ScenarioArrays, select_agents
from pnf_jax.mllm.backends import base
from pnf_jax.mllm.images import codec, tokens
from pnf_jax.mllm.images.source import ImageSource, NoImages


def agent_notes(a: ScenarioArrays, r: int, slots: Sequence[int]) -> list[str]:
  """Locating descriptions in the SDC frame ("12 m ahead, 3 m to the left, 5 m/s")."""
  sdc = np.flatnonzero(a.is_sdc[r])
  if len(sdc) and a.valid[r, sdc[0]]:
    origin, yaw = a.xy[r, sdc[0]], float(a.yaw[r, sdc[0]])
  else:
    origin, yaw = np.zeros(2, np.float32), 0.0
  c, s = np.cos(yaw), np.sin(yaw)
  rel = a.xy[r, list(slots)] - origin
  fwd, left = frames.rotate(rel[:, 0], rel[:, 1], c, -s)  # into the SDC's frame
  notes = []
  for f, l, v in zip(fwd, left, a.speed[r, list(slots)]):
    fb = f"{abs(f):.0f} m {'ahead' if f >= 0 else 'behind'}"
    lr = f"{abs(l):.0f} m to the {'left' if l >= 0 else 'right'}"
    notes.append(f"{fb}, {lr}, moving at {max(v, 0.0):.0f} m/s")
  return notes


@dataclasses.dataclass
class PlannedRequest:
  record: int
  request: base.MLLMRequest
  key: str = ""


def plan_requests(shard: str, a: ScenarioArrays, c, images: ImageSource | None = None,
                  records: Sequence[int] | None = None) -> list[PlannedRequest]:
  """The VSA and SC requests of one shard (or of its `records` only), in record order."""
  images = images or NoImages()
  classes = vocab.check_agent_classes(c.agent_classes)
  selected = select_agents(a, c.num_context_agents, classes)
  # Nearest to the SDC first: the order the prompt states and the answers follow.
  sdc_xy = np.where(a.is_sdc[..., None], a.xy, 0.0).sum(axis=1)  # [R,2]
  dist = np.linalg.norm(a.xy - sdc_xy[:, None, :], axis=-1)
  chunk = max(1, int(c.max_agents_per_request))

  def fit(data: tuple[bytes, ...]) -> tuple[bytes, ...]:
    return codec.fit_request(data, int(c.request_max_image_bytes))

  out = []
  for r in (range(len(a)) if records is None else records):
    sid = a.scenario_ids[r]
    for type_id, cls in vocab.WOMD_TYPE_TO_CLASS.items():  # unasked classes: none selected
      slots = np.flatnonzero(selected[r] & (a.agent_type[r] == type_id))
      if not len(slots):
        continue
      slots = slots[np.argsort(dist[r, slots], kind="stable")]
      for i in range(0, len(slots), chunk):
        part = tuple(int(s) for s in slots[i:i + chunk])
        imgs = images.vsa_images(shard, r, sid, part, a.step)
        rp = prompts.render_vsa(cls, agent_notes(a, r, part), c.mode, imgs.description)
        out.append(PlannedRequest(r, base.MLLMRequest(
            kind=cls, mode=c.mode, prompt=rp.text, schema=rp.schema, images=fit(imgs.data),
            num_agents=len(part), scenario_id=sid, agent_slots=part,
            time_offset_s=int(c.time_offset_s), prompt_version=rp.version)))
    imgs = images.sc_images(shard, r, sid, a.step)
    rp = prompts.render_sc(c.mode, imgs.description)
    out.append(PlannedRequest(r, base.MLLMRequest(
        kind=prompts.KIND_SCENE, mode=c.mode, prompt=rp.text, schema=rp.schema,
        images=fit(imgs.data),
        scenario_id=sid, time_offset_s=int(c.time_offset_s), prompt_version=rp.version)))
  return out


def estimate_tokens(req: base.MLLMRequest, c) -> tuple[int, int]:
  """(input, output) token estimate of a request not made yet (~4 characters a token; images
  by the provider's rule, see images/tokens.py)."""
  e = c.estimate
  rule = tokens.rule_for(e.image_token_rule,
                         c.replay_backend if c.backend == "replay" else c.backend)
  inp = len(req.prompt) // 4 + sum(tokens.image_tokens(rule, *codec.size_of(b),
                                                       tokens_per_image=e.tokens_per_image)
                                   for b in req.images)
  if req.kind == prompts.KIND_SCENE:
    return inp, e.output_tokens_sc
  return inp, e.output_tokens_vsa_base + e.output_tokens_vsa_per_agent * req.num_agents


