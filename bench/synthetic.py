"""Synthetic WOMD generation speed: scenarios per second on this machine (synthetic data).

  python bench/synthetic.py [--scenarios 200] [--workers 2]

Rows: the in-process generator by stage (CPU time per scenario, one process), with one scene
per simulation pass (`sample_scenario`) and with the writer's `scene.sample_scenarios` passes
(several scenes simulated together, the same records), and the full tool
path (`writer.write_dataset`: worker start-up, generation, serialisation, TFRecord writing) with
1 and `--workers` processes, wall clock, with start-up and steady (after the first 10 records);
the 10k projection is the steady rate plus the start-up once. The goal is 10,000 scenarios in under 5 minutes on 2
cores (33 scenarios/s). The machine is shared: numbers are noisy; rerun to compare.
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from pnf_jax.data.synthetic import behaviour, config, maps, roadgraph, scene, sensor, writer  # noqa: E402


def stage_times(n: int, scenes_per_pass: int) -> tuple[float, dict]:
  """CPU seconds per scenario, total and by stage, generating n scenarios in this process,
  `scenes_per_pass` simulated together."""
  cfg = config.get_synthetic_config()
  spent = collections.Counter()
  originals = []
  for mod, name in ((behaviour, "simulate_scenes"), (maps, "sample_map"), (sensor, "observe"),
                    (sensor, "implausible_agents"), (roadgraph, "roadgraph_features")):
    f = getattr(mod, name)
    originals.append((mod, name, f))

    def timed(*a, _f=f, _name=name, **k):
      t = time.process_time()
      try:
        return _f(*a, **k)
      finally:
        spent[_name] += time.process_time() - t
    setattr(mod, name, timed)
  try:
    t0 = time.process_time()
    jobs = [(writer.scenario_seed("train", 0, i), writer.scenario_id("train", 0, i))
            for i in range(n)]
    for sc in scene.sample_scenarios(jobs, cfg, scenes_per_pass):
      t = time.process_time()
      writer.serialize_example(sc.features, cfg.num_roadgraph_samples)
      spent["serialize_example"] += time.process_time() - t
    total = (time.process_time() - t0) / n
  finally:
    for mod, name, f in originals:
      setattr(mod, name, f)
  return total, {k: v / n for k, v in spent.items()}


def tool_rate(n: int, workers: int) -> tuple[float, float]:
  """Scenarios per second of write_dataset, wall clock: start-up included (TensorFlow import,
  worker processes), and steady (from the 10th record written to the last)."""
  cfg = config.get_synthetic_config()
  stamps = []
  with tempfile.TemporaryDirectory() as out:
    t = time.perf_counter()
    writer.write_dataset(out, "train", n, max(1, min(4, n // 10)), seed=0, cfg=cfg,
                         num_workers=workers, progress=lambda k: stamps.append(time.perf_counter()))
    total = n / (time.perf_counter() - t)
  steady = (len(stamps) - 10) / max(stamps[-1] - stamps[9], 1e-9) if len(stamps) > 20 else total
  return total, steady


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--scenarios", type=int, default=200)
  p.add_argument("--workers", type=int, default=2)
  args = p.parse_args()
  print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f} (shared machine: noisy)")
  n_stage = max(args.scenarios // 4, 10)
  passes = (1, scene.SCENES_PER_PASS)
  results = {k: stage_times(n_stage, k) for k in passes}
  print(f"\nin-process generator, {n_stage} synthetic scenarios, CPU ms per scenario")
  print(f"{'stage':24s} " + " ".join(f"{f'{k} per pass':>12s}" for k in passes))
  stages = results[passes[0]][1]
  for name in sorted(stages, key=lambda x: -stages[x]):
    print(f"{name:24s} " + " ".join(f"{1000 * results[k][1].get(name, 0.0):12.1f}" for k in passes))
  print(f"{'total':24s} " + " ".join(f"{1000 * results[k][0]:12.1f}" for k in passes))
  print(f"{'scenarios/s per core':24s} " + " ".join(f"{1 / results[k][0]:12.1f}" for k in passes))
  print(f"\nwrite_dataset, {args.scenarios} synthetic scenarios (wall clock)")
  print(f"{'workers':>8s} {'scenarios/s':>12s} {'steady/s':>9s} {'10k scenarios (min)':>20s}")
  for w in sorted({1, args.workers}):
    rate, steady = tool_rate(args.scenarios, w)
    print(f"{w:8d} {rate:12.1f} {steady:9.1f} {10_000 / steady / 60 + (args.scenarios / rate - args.scenarios / steady) / 60:20.1f}")
  print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
