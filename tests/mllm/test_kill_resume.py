"""kill -9 in the middle of tools/annotate.py, then the same command again: every request is
answered exactly once, the sidecars equal an uninterrupted run, and a third run sends nothing."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

from pnf_jax.data import sidecar
from pnf_jax.mllm import annotate, cache, config, vocab
from tests.mllm import shards

REPO = pathlib.Path(__file__).resolve().parents[2]


def _cmd(paths, out, log):
  return [sys.executable, str(REPO / "tools" / "annotate.py"), f"--input={','.join(paths)}",
          f"--sidecar_dir={out}", "--mllm.progress=False", "--mllm.concurrency=2",
          "--mllm.simulated.delay_s=0.05", f"--mllm.simulated.request_log={log}"]


def _lines(path):
  if not os.path.exists(path):
    return []
  return [json.loads(l) for l in open(path) if l.strip()]


def test_kill_and_resume(tmp_path):
  paths = shards.write_dataset(tmp_path, num_shards=3, records_per_shard=4, seed=3)
  out = str(tmp_path / "side")
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
  log1, log2, log3 = (str(tmp_path / f"requests{i}.jsonl") for i in (1, 2, 3))
  proc = subprocess.Popen(_cmd(paths, out, log1), env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE)
  deadline = time.time() + 120
  while len(_lines(log1)) < 12 and time.time() < deadline and proc.poll() is None:
    time.sleep(0.02)
  os.kill(proc.pid, signal.SIGKILL)
  proc.wait()
  assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
  db_path = os.path.join(out, "mllm_cache.sqlite")
  with cache.ResponseCache(db_path) as db:
    stored_after_kill = db.count()
  assert 0 < stored_after_kill

  done = subprocess.run(_cmd(paths, out, log2), env=env, capture_output=True, timeout=300)
  assert done.returncode == 0, done.stderr.decode()[-3000:]
  reference = str(tmp_path / "reference")
  c = config.get_mllm_config()
  c.progress = False
  ref = annotate.annotate(paths, reference, c)
  with cache.ResponseCache(db_path) as db:
    assert db.count() == ref.requests_planned  # one stored answer per request
  second = _lines(log2)
  assert len(second) == ref.requests_planned - stored_after_kill  # only the missing ones
  ident = lambda r: (r["scenario_id"], r["kind"], tuple(r["slots"]))
  assert len({ident(r) for r in second}) == len(second)
  assert len({ident(r) for r in _lines(log1) + second}) == ref.requests_planned
  for p in paths:  # nothing lost: the resumed sidecars equal an uninterrupted run's
    a, b = sidecar.read_shard(sidecar.sidecar_path(p, out), *vocab.MULTIHOT_DIMS), sidecar.read_shard(
        sidecar.sidecar_path(p, reference), *vocab.MULTIHOT_DIMS)
    assert a[0] == b[0] and (a[1] == b[1]).all() and (a[2] == b[2]).all()

  c.simulated.request_log, c.simulated.delay_s, c.concurrency = log3, 0.05, 2  # as the CLI
  again = annotate.annotate(paths, out, c)
  assert again.finished and again.requests_made == 0 and _lines(log3) == []


def test_ctrl_c_drains_in_flight_requests(tmp_path):
  paths = shards.write_dataset(tmp_path, num_shards=2, records_per_shard=4, seed=4)
  out = str(tmp_path / "side")
  log = str(tmp_path / "requests.jsonl")
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(_cmd(paths, out, log), env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE)
  deadline = time.time() + 120
  while len(_lines(log)) < 6 and time.time() < deadline and proc.poll() is None:
    time.sleep(0.02)
  os.kill(proc.pid, signal.SIGINT)
  stdout, stderr = proc.communicate(timeout=120)
  assert proc.returncode == 3, stderr.decode()[-2000:]
  assert b"interrupted by signal SIGINT" in stdout
  with cache.ResponseCache(os.path.join(out, "mllm_cache.sqlite")) as db:
    assert db.count() == len(_lines(log))  # every request sent was answered and kept
  written = [p for p in paths if os.path.exists(sidecar.sidecar_path(p, out))]
  assert len(written) < len(paths)  # the unfinished shard has no (partial) sidecar
