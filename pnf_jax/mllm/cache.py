"""Content-addressed answer cache (SQLite, WAL, one writer).

Key: sha256 over the backend identity (backend, model id, generation parameters), the
rendered prompt, the output mode and schema, the sha256 of every image sent, the prompt
version and any per-request identity the backend adds (the simulated backend: scenario and
agents). Row: raw text, parsed answers, defect counts, usage, cost, latency, finish reason and
the model version the API reported.

Every answer is committed as soon as it arrives (WAL, synchronous=NORMAL: a killed process
loses nothing committed; only a power cut may lose the last transactions), so a re-run asks
only for what is missing and a finished job asks for nothing. Errors are kept in their own
table for the report, never served as answers: a re-run tries them again.
Batch-API job names are stored before polling (`batch_jobs`), so a crash never duplicates a job.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sqlite3
import time
from typing import Any, Iterable, Sequence

from pnf_jax.mllm.backends import base

SCHEMA_VERSION = 1

_DDL = """
CREATE TABLE IF NOT EXISTS answers (
  key TEXT PRIMARY KEY, backend TEXT, model TEXT, kind TEXT, mode TEXT, scenario_id TEXT,
  text TEXT, finish_reason TEXT, block_reason TEXT, answers_json TEXT, defects_json TEXT,
  parser_version TEXT, input_tokens INTEGER, output_tokens INTEGER, thought_tokens INTEGER,
  cached_tokens INTEGER, cost REAL, latency_s REAL, model_version TEXT, attempts INTEGER,
  created REAL);
CREATE TABLE IF NOT EXISTS failures (
  key TEXT, backend TEXT, model TEXT, scenario_id TEXT, status INTEGER, message TEXT,
  created REAL);
CREATE TABLE IF NOT EXISTS batch_jobs (
  display TEXT PRIMARY KEY, name TEXT, backend TEXT, model TEXT, keys_json TEXT, state TEXT,
  created REAL, updated REAL);
CREATE TABLE IF NOT EXISTS meta (k TEXT PRIMARY KEY, v TEXT);
"""


def _canonical(value: Any) -> str:
  return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def request_key(identity: dict[str, Any], request: base.MLLMRequest,
                request_identity: dict[str, Any] | None = None) -> str:
  """The content address of one request's answer."""
  h = hashlib.sha256()
  parts = {
      "identity": identity, "prompt_version": request.prompt_version, "mode": request.mode,
      "schema": request.schema, "extra": request_identity or {},
      "images": [hashlib.sha256(b).hexdigest() for b in request.images],
  }
  h.update(_canonical(parts).encode())
  h.update(b"\0")
  h.update(request.prompt.encode())
  return h.hexdigest()


@dataclasses.dataclass
class CachedAnswer:
  """One stored answer; `answers` is a list of dicts (one dict for a scene)."""
  key: str
  text: str | None
  answers: list[dict[str, str]]
  defects: dict[str, int]
  parser_version: str
  usage: base.Usage
  cost: float = 0.0
  latency_s: float = 0.0
  model_version: str = ""
  finish_reason: str = base.FINISH_STOP
  block_reason: str = ""
  attempts: int = 1
  backend: str = ""
  model: str = ""
  kind: str = ""
  mode: str = ""
  scenario_id: str = ""


class ResponseCache:
  """The SQLite store. Use from one thread (the precompute's event loop); other processes may
  read concurrently (WAL)."""

  def __init__(self, path: str):
    self.path = path
    if os.path.dirname(path):
      os.makedirs(os.path.dirname(path), exist_ok=True)
    self._db = sqlite3.connect(path, isolation_level=None, timeout=30.0)
    self._db.execute("PRAGMA journal_mode=WAL")
    self._db.execute("PRAGMA synchronous=NORMAL")
    self._db.executescript(_DDL)
    self._db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)",
                     (str(SCHEMA_VERSION),))

  def close(self) -> None:
    self._db.close()

  def __enter__(self) -> "ResponseCache":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def get_many(self, keys: Sequence[str]) -> dict[str, CachedAnswer]:
    out: dict[str, CachedAnswer] = {}
    keys = list(dict.fromkeys(keys))
    for i in range(0, len(keys), 500):
      chunk = keys[i:i + 500]
      rows = self._db.execute(
          f"SELECT * FROM answers WHERE key IN ({','.join('?' * len(chunk))})", chunk)
      cols = [d[0] for d in rows.description]
      for row in rows:
        out[row[0]] = self._from_row(dict(zip(cols, row)))
    return out

  def get(self, key: str) -> CachedAnswer | None:
    return self.get_many([key]).get(key)

  @staticmethod
  def _from_row(r: dict[str, Any]) -> CachedAnswer:
    return CachedAnswer(
        key=r["key"], text=r["text"], answers=json.loads(r["answers_json"]),
        defects=json.loads(r["defects_json"]), parser_version=r["parser_version"],
        usage=base.Usage(r["input_tokens"], r["output_tokens"], r["thought_tokens"],
                         r["cached_tokens"]),
        cost=r["cost"], latency_s=r["latency_s"], model_version=r["model_version"],
        finish_reason=r["finish_reason"], block_reason=r["block_reason"],
        attempts=r["attempts"], backend=r["backend"], model=r["model"], kind=r["kind"],
        mode=r["mode"], scenario_id=r["scenario_id"])

  def put(self, a: CachedAnswer) -> bool:
    """Stores and commits one answer; False if the key was already there (first one wins)."""
    cur = self._db.execute(
        "INSERT OR IGNORE INTO answers VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
        (a.key, a.backend, a.model, a.kind, a.mode, a.scenario_id, a.text, a.finish_reason,
         a.block_reason, json.dumps(a.answers), json.dumps(a.defects), a.parser_version,
         a.usage.input_tokens, a.usage.output_tokens, a.usage.thought_tokens,
         a.usage.cached_tokens, a.cost, a.latency_s, a.model_version, a.attempts, time.time()))
    return cur.rowcount == 1

  def update_parse(self, key: str, answers: list[dict[str, str]], defects: dict[str, int],
                   parser_version: str) -> None:
    """Re-parsed answers for a stored raw text (after a parser change; no new query)."""
    self._db.execute("UPDATE answers SET answers_json=?, defects_json=?, parser_version=? "
                     "WHERE key=?", (json.dumps(answers), json.dumps(defects), parser_version,
                                     key))

  def record_failure(self, key: str, backend: str, model: str, scenario_id: str,
                     status: int | None, message: str) -> None:
    self._db.execute("INSERT INTO failures VALUES (?,?,?,?,?,?,?)",
                     (key, backend, model, scenario_id, status, message[:2000], time.time()))

  def count(self) -> int:
    return self._db.execute("SELECT COUNT(*) FROM answers").fetchone()[0]

  def keys(self) -> list[str]:
    return [r[0] for r in self._db.execute("SELECT key FROM answers")]

  def failures(self) -> list[tuple[str, int | None, str]]:
    return list(self._db.execute("SELECT key, status, message FROM failures"))

  def totals(self) -> dict[str, float]:
    r = self._db.execute("SELECT COUNT(*), SUM(cost), SUM(input_tokens), SUM(output_tokens) "
                         "FROM answers").fetchone()
    return {"answers": r[0], "cost": r[1] or 0.0, "input_tokens": r[2] or 0,
            "output_tokens": r[3] or 0}

  # Batch-API jobs: the intent (display name, keys) is stored before the job is created, the
  # job name before any polling, so a crash never leads to a second job for the same keys.
  def add_batch_job(self, display: str, backend: str, model: str, keys: Iterable[str]) -> None:
    now = time.time()
    self._db.execute("INSERT OR IGNORE INTO batch_jobs VALUES (?,?,?,?,?,?,?,?)",
                     (display, None, backend, model, json.dumps(list(keys)), "CREATING", now,
                      now))

  def set_batch_job_name(self, display: str, name: str) -> None:
    self._db.execute("UPDATE batch_jobs SET name=?, state='SUBMITTED', updated=? WHERE display=?",
                     (name, time.time(), display))

  def set_batch_job_state(self, display: str, state: str) -> None:
    self._db.execute("UPDATE batch_jobs SET state=?, updated=? WHERE display=?",
                     (state, time.time(), display))

  def open_batch_jobs(self, backend: str, model: str
                      ) -> list[tuple[str, str | None, list[str], str]]:
    """(display name, job name or None, keys, state) of the jobs not finished yet."""
    rows = self._db.execute("SELECT display, name, keys_json, state FROM batch_jobs WHERE "
                            "backend=? AND model=? AND state NOT IN ('DONE','FAILED') "
                            "ORDER BY created", (backend, model))
    return [(d, n, json.loads(k), s) for d, n, k, s in rows]
