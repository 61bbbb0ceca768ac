"""The simulated backend: truthful at accuracy 1, noisy as configured, stale under latency."""

import asyncio
import collections
import random

import pytest

from pnf_jax.mllm import parse, prompts, vocab
from pnf_jax.mllm.backends import base, simulated


def _truth(seed=0, n=40):
  rng = random.Random(seed)
  agents = {}
  for slot in range(n):
    cls = "vehicle" if slot % 2 else "pedestrian"
    agents[str(slot)] = {"class": cls, **{q.name: rng.choice(q.choices[:-1])
                                          for q in vocab.question_set(cls).questions}}
  return {"scenario_id": "s", "scene": {"weather": "RAINY", "time_of_day": "NIGHT",
                                        "road_type": "HIGHWAY", "intersection": "YES"},
          "agents": agents}


def _request(cls, slots, mode=prompts.MODE_TABLE, k=0):
  if cls == "scene":
    rp = prompts.render_sc(mode)
  else:
    rp = prompts.render_vsa(cls, ["x"] * len(slots), mode)
  return base.MLLMRequest(kind=cls, mode=mode, prompt=rp.text, schema=rp.schema,
                          num_agents=len(slots), scenario_id="s", agent_slots=tuple(slots),
                          time_offset_s=k)


def _ask(backend, req):
  resp = asyncio.run(backend.generate(req))
  answers, defects = parse.parse_response(req.kind, req.mode, resp.text, req.num_agents)
  return answers, defects, resp


@pytest.mark.parametrize("mode", prompts.MODES)
def test_perfect_model_returns_the_truth_through_the_real_parser(mode):
  b = simulated.SimulatedBackend(accuracy=1.0, unsure_rate=0.0, hallucination_rate=0.0,
                                 format_defect_rate=0.0)
  truth = _truth()
  b.add_truth([truth])
  slots = [1, 3, 5, 7]
  answers, defects, resp = _ask(b, _request("vehicle", slots, mode))
  assert defects == {} and resp.model_version == "simulated-v2"
  for slot, a in zip(slots, answers):
    assert a == {k: v for k, v in truth["agents"][str(slot)].items() if k != "class"}
  (scene,), _, _ = _ask(b, _request("scene", [], mode))
  assert scene == truth["scene"]


def test_the_future_oracle_answers_from_its_own_records_and_says_so():
  truth = {**_truth(0), "agents_future_oracle": _truth(1)["agents"],
           "scene_future_oracle": {"weather": "RAINY", "time_of_day": "NIGHT",
                                   "road_type": "HIGHWAY", "intersection": "NO"}}
  slots = [1, 2, 3, 4]
  got = {}
  for knowledge in simulated.KNOWLEDGE:
    b = simulated.SimulatedBackend(accuracy=1.0, unsure_rate=0.0, hallucination_rate=0.0,
                                   format_defect_rate=0.0, knowledge=knowledge)
    b.add_truth([truth])
    answers, _, resp = _ask(b, _request("vehicle", slots[::2]))
    (scene,), _, _ = _ask(b, _request("scene", []))
    got[knowledge] = (answers, scene, resp.model_version, b.identity())
  present, oracle = got["present"], got["future_oracle"]
  key = simulated.KNOWLEDGE["future_oracle"][0]
  assert oracle[0] == [{k: v for k, v in truth[key][str(s)].items() if k != "class"}
                       for s in slots[::2]]
  assert present[0] == [{k: v for k, v in truth["agents"][str(s)].items() if k != "class"}
                        for s in slots[::2]]
  assert (present[1]["intersection"], oracle[1]["intersection"]) == ("YES", "NO")
  # Named apart everywhere an answer is kept or printed: model version, cache identity.
  assert "ORACLE" in oracle[2] and "ORACLE" not in present[2] and present[3] != oracle[3]
  with pytest.raises(ValueError, match="knowledge"):
    simulated.SimulatedBackend(knowledge="tomorrow")


def test_noise_rates_and_defects_are_as_configured():
  b = simulated.SimulatedBackend(accuracy=0.8, unsure_rate=0.2, hallucination_rate=0.0,
                                 format_defect_rate=0.5, seed=1, error_model="flip")
  truth = _truth(n=400)
  b.add_truth([truth])
  right = wrong = unsure = defective = 0
  slots = [s for s in range(400) if s % 2 == 0]  # pedestrians
  for i in range(0, len(slots), 4):
    part = slots[i:i + 4]
    answers, defects, _ = _ask(b, _request("pedestrian", part))
    defective += bool(defects)
    for slot, a in zip(part, answers):
      for q, v in a.items():
        t = truth["agents"][str(slot)][q]
        unsure += v == "UNSURE"
        right += v == t
        wrong += v not in ("UNSURE", t)
  total = right + wrong + unsure
  assert 0.14 < unsure / total < 0.32  # 0.2 asked + answers lost to destructive defects
  assert 0.74 < right / (right + wrong) < 0.88
  assert 0.3 < defective / 50 <= 0.75


@pytest.mark.parametrize("error_model", simulated.ERROR_MODELS)
def test_latency_makes_only_time_varying_answers_stale(error_model):
  b = simulated.SimulatedBackend(accuracy=1.0, unsure_rate=0.0, hallucination_rate=0.0,
                                 format_defect_rate=0.0, stale_per_second=0.5,
                                 error_model=error_model)
  truth = _truth(n=400)
  b.add_truth([truth])
  changed = collections.Counter()
  counts = collections.Counter()
  slots = [s for s in range(400) if s % 2 == 1]
  for i in range(0, len(slots), 8):
    part = slots[i:i + 8]
    answers, _, _ = _ask(b, _request("vehicle", part, k=1))
    for slot, a in zip(part, answers):
      for q in vocab.VEHICLE.questions:
        counts[q.time_varying] += 1
        changed[q.time_varying] += a[q.name] != truth["agents"][str(slot)][q.name]
        if error_model == "misperceive":  # a stale answer is what some vehicle showed
          assert a[q.name] in {truth["agents"][str(s)][q.name] for s in slots}
  assert changed[False] == 0
  # stale with p=0.5, and a stale draw repeats the truth with p=1/len(options) ("flip") or
  # with the chance that a random peer shares it ("misperceive": about the same here)
  assert 0.25 < changed[True] / counts[True] < 0.45


def test_deterministic_and_missing_truth():
  b = simulated.SimulatedBackend()
  b.add_truth([_truth()])
  r = _request("vehicle", [1, 3])
  assert asyncio.run(b.generate(r)).text == asyncio.run(b.generate(r)).text
  with pytest.raises(base.BackendError, match="no hidden variables"):
    asyncio.run(b.generate(base.MLLMRequest(kind="scene", mode="table", prompt="p",
                                            scenario_id="other")))


def test_read_hidden_contract(tmp_path):
  shard = tmp_path / "training.tfrecord-00000-of-00001"
  with pytest.raises(FileNotFoundError, match="hidden-variable file"):
    simulated.read_hidden(str(shard))
  (tmp_path / (shard.name + ".hidden.jsonl")).write_text('{"scenario_id": "a", "scene": {}, "agents": {}}\n')
  b = simulated.SimulatedBackend()
  b.prepare_shard(str(shard), ["a"])
  with pytest.raises(ValueError, match="do not match"):
    b.prepare_shard(str(shard), ["b"])


def test_misperceive_answers_as_for_another_agent_of_the_scene():
  """error_model="misperceive": each agent's answers are all its own truth or all a peer's."""
  b = simulated.SimulatedBackend(accuracy=0.7, unsure_rate=0.0, hallucination_rate=0.0,
                                 format_defect_rate=0.0, error_model="misperceive", seed=3)
  truth = _truth(n=400)
  b.add_truth([truth])
  slots = [s for s in range(400) if s % 2 == 1]  # vehicles
  strip = lambda t: {k: v for k, v in t.items() if k != "class"}  # noqa: E731
  own = peer = 0
  for i in range(0, len(slots), 8):
    part = slots[i:i + 8]
    answers, _, _ = _ask(b, _request("vehicle", part))
    for slot, a in zip(part, answers):
      if a == strip(truth["agents"][str(slot)]):
        own += 1
      else:
        # Never a mix: the whole answer set is one other vehicle's truth.
        assert any(a == strip(truth["agents"][str(s)]) for s in slots if s != slot), (slot, a)
        peer += 1
  assert 0.6 < own / (own + peer) < 0.8


def test_misperceive_keeps_rare_events_rare():
  """A false "turn: YES" needs a turning peer: with none in the scene, every YES is right,
  where per-question flips make most of them false alarms."""
  agents = {}
  for slot in range(200):
    a = {q.name: q.choices[0] for q in vocab.VEHICLE.questions}  # a fixed plausible answer
    a["turn"] = "YES" if slot < 6 else "NO"
    agents[str(slot)] = {"class": "vehicle", **a}
  truths = [{"scenario_id": "s", "scene": {}, "agents": agents}]
  alarms = {}
  for model in simulated.ERROR_MODELS:
    b = simulated.SimulatedBackend(accuracy=0.85, unsure_rate=0.0, hallucination_rate=0.0,
                                   format_defect_rate=0.0, error_model=model)
    b.add_truth(truths)
    yes = right = 0
    for i in range(0, 200, 8):
      part = list(range(i, i + 8))
      answers, _, _ = _ask(b, _request("vehicle", part))
      for slot, a in zip(part, answers):
        yes += a["turn"] == "YES"
        right += a["turn"] == "YES" and slot < 6
    alarms[model] = (yes - right) / max(yes, 1)
  assert alarms["flip"] > 0.6  # about 29 false of 34
  assert alarms["misperceive"] < 0.4  # a misread vehicle is taken for a turning one 3% of the time


def test_unknown_error_model_is_refused():
  with pytest.raises(ValueError, match="error_model"):
    simulated.SimulatedBackend(error_model="random")
