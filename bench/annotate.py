"""MLLM precompute overhead: requests/s of our pipeline with the SIMULATED backend, plus the
cost estimate of annotating the full WOMD training set with a real model.

  python bench/annotate.py [--shards 4] [--records 100] [--concurrency 16]
      [--input_price 0.10 --output_price 0.40] [--train_scenarios 487002]

The simulated backend answers instantly, so the measured rate is our own overhead (read +
plan + cache + retry/limiter + parse + encode + sidecar write), the ceiling that a real
endpoint can never be limited by. Data: small WOMD-format shards with hidden variables written
by tests/mllm/shards.py (only the keys the precompute reads). Numbers are noisy on a shared
machine; the baseline (the same job on a warm cache, i.e. no backend calls) runs in the same
process.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from pnf_jax.mllm import annotate, config, parse, prompts  # noqa: E402
from pnf_jax.mllm.backends import base, simulated  # noqa: E402
from tests.mllm import shards as shard_fixtures  # noqa: E402


def _parse_rate(n: int = 2000) -> float:
  b = simulated.SimulatedBackend(format_defect_rate=0.3)
  truth = {"scenario_id": "s", "scene": {}, "agents": {
      str(i): {"class": "vehicle"} for i in range(8)}}
  b.add_truth([truth])
  rp = prompts.render_vsa("vehicle", ["x"] * 8)
  texts = []
  for i in range(64):
    req = base.MLLMRequest(kind="vehicle", mode="table", prompt=rp.text, num_agents=8,
                                    scenario_id="s", agent_slots=tuple(range(8)),
                                    time_offset_s=i % 3)
    texts.append(b.answer(req).text)
  t0 = time.perf_counter()
  for i in range(n):
    parse.parse_vsa_detailed(texts[i % 64], "vehicle", 8)
  return n / (time.perf_counter() - t0)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--shards", type=int, default=4)
  ap.add_argument("--records", type=int, default=100)
  ap.add_argument("--concurrency", type=int, default=16)
  ap.add_argument("--input_price", type=float, default=0.10,
                  help="USD per 1M input tokens (an assumption: pass your model's price)")
  ap.add_argument("--output_price", type=float, default=0.40,
                  help="USD per 1M output tokens (an assumption)")
  ap.add_argument("--train_scenarios", type=int, default=487002,
                  help="WOMD v1.x training scenarios")
  ap.add_argument("--crops_per_agent", type=int, default=3)
  ap.add_argument("--scene_images", type=int, default=3)
  args = ap.parse_args()

  root = pathlib.Path(tempfile.mkdtemp(prefix="bench_annotate_"))
  paths = shard_fixtures.write_dataset(root, args.shards, args.records, seed=0)
  c = config.get_mllm_config()
  c.progress = False
  c.concurrency = args.concurrency
  out = str(root / "side")
  annotate.annotate(paths[:1], str(root / "warmup"), c)  # TF tracing, imports: not overhead
  cold = annotate.annotate(paths, out, c)
  warm = annotate.annotate(paths, out, c)
  dry = annotate.annotate(paths, str(root / "dry"), c, dry_run=True)
  parse_rate = _parse_rate()

  print(f"machine: {platform.machine()} {platform.processor() or '?'}, {os.cpu_count()} CPUs, "
        f"python {platform.python_version()} (shared machine: noisy)")
  print(annotate.SIMULATED_LABEL)
  print(f"{'run':<34}{'requests':>10}{'seconds':>10}{'req/s':>10}")
  for name, r, n in (("cold cache (simulated backend)", cold, cold.requests_made),
                     ("warm cache (no backend calls)", warm, warm.requests_planned)):
    print(f"{name:<34}{n:>10}{r.seconds:>10.2f}{n / r.seconds:>10.0f}")
  print(f"{'parser alone (8-agent VSA table)':<34}{2000:>10}{'':>10}{parse_rate:>10.0f}")
  print(f"cold/warm time ratio: {cold.seconds / warm.seconds:.2f}; "
        f"defects in {cold.responses_with_defects}/{cold.responses} simulated responses")

  # Full-WOMD cost estimate from the planned requests per scenario (synthetic scenes: their
  # agent counts differ from real WOMD; the images are what the paper's prompts carry).
  per_scn = dry.requests_planned / dry.records
  vsa = dry.requests_planned - dry.records
  agents_per_vsa = 0.0
  planned = []
  for p in paths[:1]:
    planned = annotate.plan_requests(p, annotate.read_shard_arrays(p), c)
  vs = [q.request for q in planned if q.request.kind != "scene"]
  agents_per_vsa = sum(r.num_agents for r in vs) / max(len(vs), 1)
  img_tok = c.estimate.tokens_per_image
  in_tok = dry.estimated_input_tokens / dry.requests_planned
  out_tok = dry.estimated_output_tokens / dry.requests_planned
  imgs_vsa = agents_per_vsa * args.crops_per_agent + args.scene_images
  img_per_req = (vsa / dry.records * imgs_vsa + 1) / per_scn
  n_req = per_scn * args.train_scenarios
  tot_in = n_req * (in_tok + img_per_req * img_tok)
  tot_out = n_req * out_tok
  cost = (tot_in * args.input_price + tot_out * args.output_price) / 1e6
  print(f"\nWOMD training set estimate ({args.train_scenarios} scenarios; assumptions: "
        f"{per_scn:.2f} requests/scenario and {agents_per_vsa:.1f} agents/VSA request as "
        f"planned on the synthetic shards, {args.crops_per_agent} crops/agent + "
        f"{args.scene_images} scene images per VSA request, 1 image per SC, {img_tok} "
        f"tokens/image, ${args.input_price}/M in, ${args.output_price}/M out)")
  print(f"{'requests':<22}{n_req:>16,.0f}")
  print(f"{'input tokens':<22}{tot_in:>16,.0f}")
  print(f"{'output tokens':<22}{tot_out:>16,.0f}")
  print(f"{'cost (USD)':<22}{cost:>16,.0f}   (batch API: about half)")
  print(f"{'our overhead (hours)':<22}{n_req / (cold.requests_made / cold.seconds) / 3600:>16.2f}"
        "   at the cold-cache rate above")


if __name__ == "__main__":
  main()
