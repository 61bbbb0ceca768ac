"""Images through the real SDKs to a fake server on 127.0.0.1: the bytes that arrive decode to
the rendered images, in the order the prompt names them, online and from the annotate tool."""

import asyncio
import os
import subprocess
import sys

import numpy as np
import pytest

from pnf_jax.data import sidecar
from pnf_jax.mllm import annotate, cache, config, prompts, vocab
from pnf_jax.mllm.backends import base, factory, gemini, openai_compat
from pnf_jax.mllm.images import codec
from pnf_jax.mllm.images import create as images_lib
from tests.mllm import fake_llm_server as fake
from tests.mllm import shards

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")
WOMD = os.path.join(ROOT, "..", "shared", "fixtures", "womd", "motion_data_one_example.tfrecord")


def _sent(api: str, body: dict) -> tuple[str, list[tuple[str, bytes]]]:
  """(prompt text, [(MIME, bytes)]) of one request as the server received it."""
  if api == "gemini":
    parts = body["contents"][0]["parts"]
    return parts[-1]["text"], [fake.inline_image(p) for p in parts[:-1]]
  content = body["messages"][0]["content"]
  return content[-1]["text"], [fake.data_url_image(p) for p in content[:-1]]


def _answer_for(prompt: str) -> str:
  return fake.table_answer(prompt, "<UNSURE> <DAY> <RESIDENTIAL> <YES>")


def _responder(api):
  def respond(path, body):
    prompt, _ = _sent(api, body)
    return (fake.gemini_ok if api == "gemini" else fake.openai_ok)(_answer_for(prompt))
  return respond


@pytest.mark.parametrize("api", ["gemini", "openai"])
def test_two_images_arrive_in_order_with_their_types(api, monkeypatch):
  monkeypatch.setenv("GOOGLE_API_KEY", "k")
  monkeypatch.setenv("OPENAI_API_KEY", "k")
  rgb = np.zeros((32, 48, 3), np.uint8)
  rgb[:, :24] = (255, 0, 0)
  png, jpeg = codec.encode_png(rgb), codec.encode_jpeg(rgb[::-1])
  rp = prompts.render_sc(prompts.MODE_TABLE, "Image 1 is a map; image 2 a photo.")
  req = base.MLLMRequest(kind="scene", mode=prompts.MODE_TABLE, prompt=rp.text,
                         images=(png, jpeg), scenario_id="s")
  with fake.FakeLLMServer(responder=_responder(api)) as s:
    backend = (gemini.GeminiBackend("g", base_url=s.url, timeout_s=5) if api == "gemini" else
               openai_compat.OpenAICompatBackend("q", base_url=s.url + "/v1", timeout_s=5))

    async def go():
      try:
        return await backend.generate(req)
      finally:
        await backend.aclose()
    assert "Final answer" in asyncio.run(go()).text
    (r,) = s.requests
  prompt, images = _sent(api, r["body"])
  assert prompt == rp.text and "Images: Image 1 is a map" in prompt
  assert images == [("image/png", png), ("image/jpeg", jpeg)]
  assert (codec.decode(images[0][1]) == rgb).all()


@pytest.mark.parametrize("api", ["gemini", "openai"])
def test_annotate_sends_each_request_its_rendering(api, tmp_path, monkeypatch):
  monkeypatch.setenv("GOOGLE_API_KEY", "k")
  monkeypatch.setenv("OPENAI_API_KEY", "k")
  paths = shards.write_dataset(tmp_path, num_shards=1, records_per_shard=2, seed=3)
  out = str(tmp_path / "side")
  c = config.get_mllm_config()
  c.progress, c.backend, c.model, c.images = False, api, "m", "bev"
  with fake.FakeLLMServer(responder=_responder(api)) as s:
    c.base_url = s.url if api == "gemini" else s.url + "/v1"
    r = annotate.annotate(paths, out, c)
    assert r.finished and r.defects == {} and r.requests_without_images == 0, r.table()
    received = [_sent(api, q["body"]) for q in s.requests]
  with cache.ResponseCache(os.path.join(out, "mllm_cache.sqlite")) as db:
    planned = annotate.Annotator(factory.create_backend(c), db, c, out,
                                 images_lib.create_image_source(c))._load(paths[0], True).planned
  # Each request arrives with its own rendering (two SC prompts share a text, not pixels).
  by_content = {(p.request.prompt, p.request.images): p.request for p in planned}
  assert len(received) == len(planned) == len(by_content)
  kinds = set()
  for prompt, images in received:
    want = by_content[(prompt, tuple(b for _, b in images))]
    kinds.add(want.kind)
    assert len(images) == 1 and images[0][0] == "image/png"
    red = (codec.decode(images[0][1]) == (255, 0, 0)).all(-1).any()
    assert red == (want.kind != "scene")  # the asked agents are boxed in red, the SC is not
  assert kinds == {"vehicle", "pedestrian", "cyclist", "scene"}
  _, agent, _ = sidecar.read_shard(sidecar.sidecar_path(paths[0], out), *vocab.MULTIHOT_DIMS)
  assert agent[..., vocab.agent_flag_column("cyclist")].sum() > 0


@pytest.mark.skipif(not os.path.exists(WOMD), reason="needs ../shared (the real WOMD record)")
def test_annotate_tool_on_the_real_womd_record(tmp_path):
  out = tmp_path / "side"
  with fake.FakeLLMServer(responder=_responder("openai")) as s:
    env = dict(os.environ, OPENAI_API_KEY="any", TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "tools", "annotate.py"), f"--input={WOMD}",
         f"--sidecar_dir={out}", "--mllm.backend=openai", f"--mllm.base_url={s.url}/v1",
         "--mllm.model=any", "--mllm.images=bev", "--mllm.progress=false"],
        capture_output=True, text=True, env=env, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    received = [_sent("openai", q["body"]) for q in s.requests]
  vsa = [(p, im) for p, im in received if "Final answer" not in p]
  sc = [(p, im) for p, im in received if "Final answer" in p]
  assert len(sc) == 1 and len(vsa) >= 2
  for prompt, images in vsa:
    assert len(images) == 1 and "outlined in red" in prompt
    assert (codec.decode(images[0][1]) == (255, 0, 0)).all(-1).sum() > 50
  assert "centred on your car" in sc[0][0]
  ids, agent, scene = sidecar.read_shard(sidecar.sidecar_path(WOMD, str(out)),
                                         *vocab.MULTIHOT_DIMS)
  assert len(ids) == 1 and scene[0, vocab.scene_column("intersection", "YES")] == 1
  flags = [vocab.agent_flag_column(k) for k in vocab.AGENT_CLASSES]
  asked = sum(sum(1 for line in p.splitlines() if line[:1].isdigit() and ". " in line[:4])
              for p, _ in vsa)
  assert agent[0][:, flags].sum() == asked  # every agent asked got its answers
