"""The one image-source interface of the precompute: what a request shows the MLLM.

A source turns (shard, record, agents of a request, annotation step) into `Images`: the encoded
bytes in the order they are sent, and one sentence for the prompt saying what they are (a
rendered top-down map with numbered boxes, camera frames with red boxes, crops). The prompt
quotes that sentence, so the text and the pixels can never disagree, and the sentence is part
of the rendered prompt (and so of the cache key).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence


@dataclasses.dataclass(frozen=True)
class Images:
  """Images of one request.

  Attributes:
    data: encoded PNG or JPEG bytes, in the order the description names them.
    description: how the prompt introduces them ("" when there are none).
  """
  data: tuple[bytes, ...] = ()
  description: str = ""

  def __len__(self) -> int:
    return len(self.data)


class ImageSource(Protocol):
  """Images for the VSA requests (agents `slots`, numbered 1.. in that order) and the SC."""

  name: str

  def vsa_images(self, shard: str, record: int, scenario_id: str, slots: Sequence[int],
                 step: int) -> Images: ...

  def sc_images(self, shard: str, record: int, scenario_id: str, step: int) -> Images: ...


class NoImages:
  """Text-only requests (the simulated backend needs no images)."""

  name = "none"

  def vsa_images(self, shard, record, scenario_id, slots, step) -> Images:
    del shard, record, scenario_id, slots, step
    return Images()

  def sc_images(self, shard, record, scenario_id, step) -> Images:
    del shard, record, scenario_id, step
    return Images()
