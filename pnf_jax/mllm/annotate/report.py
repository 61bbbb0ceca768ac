"""What an annotation run did: requests, cache hits, failures, cost, answer defects."""

from __future__ import annotations

import dataclasses
from typing import Any

SIMULATED_LABEL = ("SIMULATED MLLM answers (from the records' hidden variables: the synthetic "
                   "generator's, or nuScenes annotators' labels; no model called)")


@dataclasses.dataclass
class Report:
  """What a run did. `requests_made` counts every attempt (each one is billed)."""
  backend: str = ""
  model: str = ""
  simulated: bool = False
  dry_run: bool = False
  shards: int = 0
  shards_written: int = 0
  shards_incomplete: int = 0
  records: int = 0
  requests_planned: int = 0
  requests_without_images: int = 0  # with an image source on: e.g. no camera saw the agents
  cache_hits: int = 0
  answered: int = 0  # new answers stored by this run
  failed: int = 0  # requests that failed for good (sidecar rows stay zero)
  duplicates: int = 0  # answers that were already stored (must stay 0)
  requests_made: int = 0  # attempts sent to the backend (0 for a replay)
  retries: int = 0
  rate_limited: int = 0
  errors: dict[str, int] = dataclasses.field(default_factory=dict)
  cost: float = 0.0
  input_tokens: int = 0
  output_tokens: int = 0
  estimated_input_tokens: int = 0
  estimated_output_tokens: int = 0
  estimated_cost: float = 0.0
  responses: int = 0  # answers used for the sidecars (hits + new)
  responses_with_defects: int = 0
  defects: dict[str, int] = dataclasses.field(default_factory=dict)
  batch: dict[str, Any] = dataclasses.field(default_factory=dict)  # batch-API pass, if any
  stopped: str = ""  # why the run stopped early ("" = it finished)
  seconds: float = 0.0

  @property
  def finished(self) -> bool:
    return not self.stopped and self.shards_incomplete == 0

  def table(self) -> str:
    rows = [("backend", f"{self.backend} ({self.model})" + (" [SIMULATED]" if self.simulated
                                                             else ""))]
    rows += [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
             if f.name not in ("backend", "model", "simulated", "defects", "errors", "batch")]
    if self.batch:
      rows.append(("batch", self.batch))
    rows += [("errors", dict(self.errors) or "-"),
             ("defects", ", ".join(f"{k}={v}" for k, v in sorted(self.defects.items())) or "-")]
    width = max(len(str(k)) for k, _ in rows)
    lines = [f"{str(k).ljust(width)}  {v:.4f}" if isinstance(v, float) else
             f"{str(k).ljust(width)}  {v}" for k, v in rows]
    if self.simulated:
      lines.insert(0, SIMULATED_LABEL)
    return "\n".join(lines)


