"""Plan: the VSA and SC requests of one shard (prompts, images, token estimates)."""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np

from pnf_jax.data import frames
from pnf_jax.mllm import prompts, vocab
from pnf_jax.mllm.annotate.select import ScenarioArrays, select_agents
from pnf_jax.mllm.backends import base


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


class ImageSource(Protocol):
  """Images for a request (the visual-prompts issue provides a real one)."""

  def vsa_images(self, shard: str, record: int, scenario_id: str, slots: Sequence[int],
                 step: int) -> tuple[bytes, ...]: ...

  def sc_images(self, shard: str, record: int, scenario_id: str, step: int
                ) -> tuple[bytes, ...]: ...


class NoImages:
  """Text-only requests (the simulated backend needs no images)."""

  def vsa_images(self, shard, record, scenario_id, slots, step):
    return ()

  def sc_images(self, shard, record, scenario_id, step):
    return ()


@dataclasses.dataclass
class PlannedRequest:
  record: int
  request: base.MLLMRequest
  key: str = ""


def plan_requests(shard: str, a: ScenarioArrays, c, images: ImageSource | None = None
                  ) -> list[PlannedRequest]:
  """The VSA and SC requests of one shard, in record order."""
  images = images or NoImages()
  selected = select_agents(a, c.num_context_agents)
  # Nearest to the SDC first: the order the prompt states and the answers follow.
  sdc_xy = np.where(a.is_sdc[..., None], a.xy, 0.0).sum(axis=1)  # [R,2]
  dist = np.linalg.norm(a.xy - sdc_xy[:, None, :], axis=-1)
  chunk = max(1, int(c.max_agents_per_request))
  out = []
  for r, sid in enumerate(a.scenario_ids):
    for type_id, cls in vocab.WOMD_TYPE_TO_CLASS.items():
      slots = np.flatnonzero(selected[r] & (a.agent_type[r] == type_id))
      if not len(slots):
        continue
      slots = slots[np.argsort(dist[r, slots], kind="stable")]
      for i in range(0, len(slots), chunk):
        part = tuple(int(s) for s in slots[i:i + chunk])
        imgs = tuple(images.vsa_images(shard, r, sid, part, a.step))
        rp = prompts.render_vsa(cls, agent_notes(a, r, part), c.mode,
                                num_images_per_agent=len(imgs) // max(len(part), 1))
        out.append(PlannedRequest(r, base.MLLMRequest(
            kind=cls, mode=c.mode, prompt=rp.text, schema=rp.schema, images=imgs,
            num_agents=len(part), scenario_id=sid, agent_slots=part,
            time_offset_s=int(c.time_offset_s), prompt_version=rp.version)))
    imgs = tuple(images.sc_images(shard, r, sid, a.step))
    rp = prompts.render_sc(c.mode, num_images=len(imgs))
    out.append(PlannedRequest(r, base.MLLMRequest(
        kind=prompts.KIND_SCENE, mode=c.mode, prompt=rp.text, schema=rp.schema, images=imgs,
        scenario_id=sid, time_offset_s=int(c.time_offset_s), prompt_version=rp.version)))
  return out


def estimate_tokens(req: base.MLLMRequest, c) -> tuple[int, int]:
  """(input, output) token estimate of a request not made yet (~4 characters a token)."""
  e = c.estimate
  inp = len(req.prompt) // 4 + e.tokens_per_image * len(req.images)
  if req.kind == prompts.KIND_SCENE:
    return inp, e.output_tokens_sc
  return inp, e.output_tokens_vsa_base + e.output_tokens_vsa_per_agent * req.num_agents


