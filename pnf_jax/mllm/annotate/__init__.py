"""The MLLM precompute: WOMD (or synthetic) shards -> cached MLLM answers -> sidecar shards.

Per scenario: VSA requests for the agents to annotate (the `tracks_to_predict` targets and,
per target, its `num_context_agents` nearest vehicles/pedestrians), one request per class and
up to `max_agents_per_request` agents (nearest to the SDC first), plus one SC request. The SDC
itself is never asked (the cameras are on it), nor are agents of type "other"; which of
vehicles, pedestrians and cyclists are asked is `mllm.agent_classes`. The images of each request
come from the run's image source (`mllm.images`, pnf_jax/mllm/images/): a rendered top-down map
with the request's agents numbered, or camera frames and crops.

Latency study (`time_offset_s` = k): everything is taken at step t0 - 10k of the record
(clipped to its first step: a WOMD record holds 1 s of history, so k=2 uses step 0 as k=1
does): which agents exist and are chosen, their positions in the prompt and the images; the
simulated backend additionally makes time-varying answers stale (see backends/simulated.py).
The resulting sidecar is consumed at t0, as in the paper's latency study.

The parts, in the order a run uses them:
  select.py  read a shard's agent tables at the annotation step; choose the agents to ask
  plan.py    the VSA and SC requests of a shard (prompts, images, token estimates)
  run.py     `annotate`: cache, worker pool, retries, batch-API pass, sidecars, manifest
  report.py  what a run did (`Report`)

Execution: a producer reads shards with tf.data (one batched parse per 256 records), plans
requests, serves cache hits and queues misses for `concurrency` workers; each worker runs
the single retry policy under the pool-wide limiter, parses, and commits the answer before
taking the next. A shard's sidecar is written (atomically) once all its requests are
answered; a stopped run (cost ceiling, per-day quota, bad key/model, Ctrl-C) writes no
partial sidecar and loses no answer: re-running the same command continues.
"""

from pnf_jax.mllm.annotate.plan import PlannedRequest, agent_notes, estimate_tokens, plan_requests
from pnf_jax.mllm.annotate.report import SIMULATED_LABEL, Report
from pnf_jax.mllm.annotate.run import Annotator, annotate
from pnf_jax.mllm.annotate.select import (ScenarioArrays, annotation_step, askable,
                                          read_shard_arrays, select_agents)
