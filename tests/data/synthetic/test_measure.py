"""The history-leakage measurement: the hidden answers add what 1 s of history does not show."""

from pnf_jax.data.synthetic import measure


def test_history_does_not_decide_the_hidden_intentions(synthetic_shards):
  r = measure.measure_history_leakage(synthetic_shards)
  for k, v in r.items():
    if "rate" in v:
      assert 0.0 <= v["rate"] <= 1.0 and v["count"] > 0, k
  brake = r["slow_down | plain history, signal=BRAKE LIGHTS"]
  none = r["slow_down | plain history, signal=NONE"]
  assert brake["count"] >= 5 and brake["rate"] > none["rate"] + 0.3
  # A pedestrian standing still at the current step may or may not cross.
  standing = r["cross | standing still at the current step"]
  assert standing["count"] >= 5 and 0.03 < standing["rate"] < 0.97
  # Most slow-downs are not yet visible in the history.
  assert r["slow_down: decided by history"]["rate"] < 0.8
  print(measure.format_table(r))
