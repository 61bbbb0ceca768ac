"""The measurements: the hidden answers add what 1 s of history does not show, and the hidden
plans move the near future."""

from pnf_jax.data.synthetic import measure


def test_history_does_not_decide_the_hidden_intentions(synthetic_shards):
  r = measure.measure_history_leakage(synthetic_shards)
  for k, v in r.items():
    if "rate" in v:
      assert 0.0 <= v["rate"] <= 1.0 and v["count"] > 0, k
  brake = r["slow_down | plain history, signal=BRAKE LIGHTS"]
  none = r["slow_down | plain history, signal=NONE"]
  assert brake["count"] >= 3 and brake["rate"] > none["rate"] + 0.3
  # A pedestrian standing still at the current step may or may not cross.
  standing = r["cross | standing still at the current step"]
  assert standing["count"] >= 5 and 0.03 < standing["rate"] < 0.97
  # Most slow-downs are not yet visible in the history.
  assert r["slow_down: decided by history"]["rate"] < 0.8
  print(measure.format_table(r))


def test_hidden_answers_explain_future_beyond_the_history(synthetic_examples):
  r = measure.measure_hidden_effect(synthetic_examples)
  for subset in ("all targets", "demo targets"):
    res = r[subset]
    assert res["count"] > 40 and res["class mix"]["pedestrian"] > 0.05
    assert res["any intention YES and not shown by the history"] > 0.05
    for h in measure.HORIZONS_S:
      assert res[f"{h}s error, history + hidden (m)"] < res[f"{h}s error, history only (m)"]
  print(measure.format_effect_table(r))


def test_hidden_plans_move_the_future_not_the_history():
  r = measure.counterfactual_effect(num_scenarios=16, seed=3)
  assert {"junction", "kerb", "slow_down"} <= set(r)
  # The 1 s history is the same whichever plan (a turner may brake for the bend a little).
  for plan, tolerance in (("junction", 0.5), ("kerb", 0.05), ("slow_down", 0.05), ("pull_out", 0.05)):
    if plan in r:
      assert r[plan]["history p90 (m)"] < tolerance, (plan, r[plan])
  assert r["junction"]["8s mean gap (m)"] > 10.0  # turning or not: far apart after 8 s
  assert r["slow_down"]["5s mean gap (m)"] > 2.0
  assert r["kerb"]["8s mean gap (m)"] > 1.0
  print(measure.format_counterfactual_table(r))


def test_targets_prefer_agents_whose_plans_decide_the_future():
  """The first tracks_to_predict (what the demo trains on) are mostly agents with a hidden
  plan, of several kinds, with some plain ones too."""
  mix = measure.target_plan_mix(num_scenarios=12, seed=1)
  demo, every = mix["demo targets"], mix["all targets"]
  assert 0.3 < 1.0 - demo["none"] < 0.9
  assert demo["none"] <= every["none"]
  assert len(demo) >= 4
