"""MLLM precompute overhead: requests/s of our pipeline with the SIMULATED backend, with and
without rendered images, plus the cost estimate of annotating the WOMD training set.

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
  # The same job with the images a real backend gets (a rendered top-down map per request):
  # the simulated backend reads no pixels, so the difference is the rendering.
  ci = c.copy_and_resolve_references()
  ci.images = "bev"
  ci.estimate.image_token_rule = "gemini"
  annotate.annotate(paths[:1], str(root / "warmup_bev"), ci)
  cold_bev = annotate.annotate(paths, str(root / "side_bev"), ci)
  dry = annotate.annotate(paths, str(root / "dry"), ci, dry_run=True)
  parse_rate = _parse_rate()

  print(f"machine: {platform.machine()} {platform.processor() or '?'}, {os.cpu_count()} CPUs, "
        f"python {platform.python_version()} (shared machine: noisy)")
  print(annotate.SIMULATED_LABEL)
  print(f"{'run':<40}{'requests':>10}{'seconds':>10}{'req/s':>10}")
  for name, r, n in (("cold cache (simulated backend)", cold, cold.requests_made),
                     ("warm cache (no backend calls)", warm, warm.requests_planned),
                     ("cold cache, images=bev (rendered)", cold_bev, cold_bev.requests_made)):
    print(f"{name:<40}{n:>10}{r.seconds:>10.2f}{n / r.seconds:>10.0f}")
  print(f"{'parser alone (8-agent VSA table)':<40}{2000:>10}{'':>10}{parse_rate:>10.0f}")
  print(f"cold/warm time ratio: {cold.seconds / warm.seconds:.2f}; "
        f"defects in {cold.responses_with_defects}/{cold.responses} simulated responses")

  # Full-WOMD cost estimate from the dry run over the planned requests, images included
  # (one 512 x 512 rendering per request, Gemini's token rule). The shards are the test
  # fixtures': their agent counts differ from real WOMD.
  per_scn = dry.requests_planned / dry.records
  in_tok = dry.estimated_input_tokens / dry.requests_planned
  out_tok = dry.estimated_output_tokens / dry.requests_planned
  n_req = per_scn * args.train_scenarios
  tot_in, tot_out = n_req * in_tok, n_req * out_tok
  cost = (tot_in * args.input_price + tot_out * args.output_price) / 1e6
  print(f"\nWOMD training set estimate ({args.train_scenarios} scenarios; {per_scn:.2f} "
        f"requests/scenario as planned on the fixture shards, one bev image per request, "
        f"{in_tok:.0f} input and {out_tok:.0f} output tokens per request, "
        f"${args.input_price}/M in, ${args.output_price}/M out)")
  print(f"{'requests':<22}{n_req:>16,.0f}")
  print(f"{'input tokens':<22}{tot_in:>16,.0f}")
  print(f"{'output tokens':<22}{tot_out:>16,.0f}")
  print(f"{'cost (USD)':<22}{cost:>16,.0f}   (batch API: about half)")
  rate = cold_bev.requests_made / cold_bev.seconds
  print(f"{'our overhead (hours)':<22}{n_req / rate / 3600:>16.2f}"
        "   at the rendered cold-cache rate above")


if __name__ == "__main__":
  main()
