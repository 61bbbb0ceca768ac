"""A fake Gemini / OpenAI-compatible HTTP server on 127.0.0.1 for testing the real SDKs.

It speaks the wire formats the SDKs expect (generateContent and chat/completions), plays a
script of actions (status, JSON or raw body, headers, delay) and records every request.
"""

from __future__ import annotations

import base64
import collections
import http.server
import json
import threading
import time
from typing import Any, Callable

from pnf_jax.mllm import vocab


def gemini_ok(text: str | None, finish: str = "STOP", model_version: str = "gemini-fake-001",
              usage: dict | None = None, **extra) -> dict:
  parts = [] if text is None else [{"text": text}]
  body = {"candidates": [{"content": {"role": "model", "parts": parts}, "finishReason": finish,
                          "index": 0}],
          "usageMetadata": usage or {"promptTokenCount": 100, "candidatesTokenCount": 20,
                                     "totalTokenCount": 120},
          "modelVersion": model_version}
  body.update(extra)
  return {"status": 200, "body": body}


def gemini_error(status: int, message: str = "error", status_name: str = "ERROR",
                 details: list | None = None, headers: dict | None = None) -> dict:
  return {"status": status, "headers": headers or {},
          "body": {"error": {"code": status, "status": status_name, "message": message,
                             "details": details or []}}}


def openai_ok(text: str | None, finish: str = "stop", model: str = "qwen-fake",
              refusal: str | None = None) -> dict:
  msg = {"role": "assistant", "content": text}
  if refusal:
    msg["refusal"] = refusal
  return {"status": 200, "body": {
      "id": "chatcmpl-1", "object": "chat.completion", "created": 1, "model": model,
      "choices": [{"index": 0, "finish_reason": finish, "message": msg}],
      "usage": {"prompt_tokens": 100, "completion_tokens": 20, "total_tokens": 120}}}


def openai_error(status: int, message: str = "error", code: str | None = None,
                 headers: dict | None = None) -> dict:
  return {"status": status, "headers": headers or {},
          "body": {"error": {"message": message, "type": code or "error", "code": code}}}


def inline_image(part: dict) -> tuple[str, bytes]:
  """(MIME type, bytes) of a Gemini inline-data part (the SDK writes keys in mixed case)."""
  d = part.get("inlineData") or part["inline_data"]
  data = d["data"]  # standard or URL-safe base64, padded or not (the SDK sends URL-safe)
  data = data.replace("-", "+").replace("_", "/") + "=" * (-len(data) % 4)
  return d.get("mimeType") or d["mime_type"], base64.b64decode(data)


def data_url_image(part: dict) -> tuple[str, bytes]:
  """(MIME type, bytes) of an OpenAI `image_url` content part holding a data URL."""
  url = part["image_url"]["url"]
  head, data = url.split(",", 1)
  if not head.startswith("data:") or not head.endswith(";base64"):
    raise ValueError(f"not a base64 data URL: {head[:40]}")
  return head[5:-len(";base64")], base64.b64decode(data)


def table_answer(prompt: str, sc_answer: str = "<SUNNY> <DAY> <RESIDENTIAL> <YES>") -> str:
  """A well-formed answer to one of our prompts: for a VSA prompt, a table with the first
  choice of every question, one row per listed agent; for the SC prompt, `sc_answer`."""
  if "Final answer" in prompt:
    return f"Logic: test.\nFinal answer: {sc_answer}"
  n = sum(1 for line in prompt.splitlines() if line[:1].isdigit() and ". " in line[:4])
  cls = next(c for c in vocab.AGENT_CLASSES if f"1. {c} 1:" in prompt)
  qs = vocab.question_set(cls)
  head = "| " + " | ".join(q.header for q in qs.questions) + " |\n" + "|---" * len(qs.questions) + "|"
  rows = "\n".join("| " + " | ".join(q.choices[0] for q in qs.questions) + " |" for _ in range(n))
  return f"Reasoning.\n<ANSWER>\n{head}\n{rows}\n</ANSWER>"


class FakeLLMServer:
  """Usage: `with FakeLLMServer() as s: s.script(...); client(base_url=s.url)`."""

  def __init__(self, responder: Callable[[str, Any], dict] | None = None):
    self._script: collections.deque = collections.deque()
    self.responder = responder
    self.requests: list[dict[str, Any]] = []
    self._lock = threading.Lock()
    server = self

    class Handler(http.server.BaseHTTPRequestHandler):
      protocol_version = "HTTP/1.1"

      def log_message(self, *args):
        pass

      def do_GET(self):  # noqa: N802
        self._handle("GET", None)

      def do_POST(self):  # noqa: N802
        n = int(self.headers.get("content-length") or 0)
        raw = self.rfile.read(n)
        try:
          body = json.loads(raw)
        except ValueError:
          body = raw
        self._handle("POST", body)

      def _handle(self, method, body):
        with server._lock:
          server.requests.append({"method": method, "path": self.path,
                                  "headers": dict(self.headers), "body": body})
          action = server._script.popleft() if server._script else None
        if action is None:
          action = (server.responder(self.path, body) if server.responder
                    else {"status": 500, "body": {"error": {"message": "no script"}}})
        if action.get("delay"):
          time.sleep(action["delay"])
        payload = action.get("raw")
        if isinstance(payload, str):
          payload = payload.encode()
        if payload is None:
          payload = json.dumps(action.get("body", {})).encode()
        try:
          self.send_response(action.get("status", 200))
          self.send_header("content-type", "application/json")
          for k, v in action.get("headers", {}).items():
            self.send_header(k, v)
          self.send_header("content-length", str(len(payload)))
          self.end_headers()
          self.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):
          pass  # the client gave up (timeout test)

    self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    self._server.daemon_threads = True
    self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                    daemon=True)

  @property
  def url(self) -> str:
    return f"http://127.0.0.1:{self._server.server_address[1]}"

  def script(self, *actions: dict) -> None:
    with self._lock:
      self._script.extend(actions)

  def __enter__(self) -> "FakeLLMServer":
    self._thread.start()
    return self

  def __exit__(self, *exc) -> None:
    self._server.shutdown()
    self._server.server_close()
