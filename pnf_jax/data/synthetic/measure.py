"""Measurements of a synthetic dataset: what the history reveals, and the trajectory mix.

How much of the hidden 3 s intention one second of history already reveals:

`measure_history_leakage(shard_paths)` reads synthetic shards as a history-only model sees them
(the WOMD tf.Example states, steps 0..10) beside their hidden answers, and returns, per
intention, how often a YES is already decided by the history (a turn already under way, a
deceleration already visible, already stopped), plus conditional rates that show what the
hidden variables add (a turn signal or brake lights on a vehicle whose history is still plain,
a pedestrian standing at the kerb). Pure numpy over parsed records.
"""

from __future__ import annotations

import numpy as np

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import hidden as hidden_lib

HISTORY_TURN_DEG = 10.0  # heading change over the 1 s history that reveals a turn under way
HISTORY_DECEL = 1.0  # m/s^2 mean deceleration over the history that reveals a slow-down


def _read(paths):
  import tensorflow as tf

  spec = womd_spec.parsing_spec()
  keep = ["scenario/id", "state/type"] + [f"state/{span}/{k}" for span in ("past", "current", "future")
                                          for k in ("bbox_yaw", "speed", "valid")]
  spec = {k: spec[k] for k in keep}
  for path in paths:
    records = hidden_lib.read_hidden(path)
    i = 0
    for batch in tf.data.TFRecordDataset(path).batch(32).map(lambda r: tf.io.parse_example(r, spec)):
      b = {k: v.numpy() for k, v in batch.items()}
      for row in range(b["scenario/id"].shape[0]):
        rec = records[i]
        i += 1
        if rec["scenario_id"].encode() != b["scenario/id"][row]:
          raise ValueError(f"{path}: record {i - 1}: hidden file out of order")
        yield {k: v[row] for k, v in b.items()}, rec


def history_cues(f: dict) -> dict:
  """[128] arrays of what 1 s of history shows: full history, heading change, deceleration."""
  yaw = np.concatenate([f["state/past/bbox_yaw"], f["state/current/bbox_yaw"]], 1)
  speed = np.concatenate([f["state/past/speed"], f["state/current/speed"]], 1)
  valid = np.concatenate([f["state/past/valid"], f["state/current/valid"]], 1).astype(bool)
  dh = np.degrees(np.abs(np.angle(np.exp(1j * (yaw[:, -1] - yaw[:, 0])))))
  fut_yaw, fut_speed = f["state/future/bbox_yaw"], f["state/future/speed"]
  fut_valid = f["state/future/valid"].astype(bool)
  fut_turn = np.degrees(np.abs(np.angle(np.exp(1j * (fut_yaw - yaw[:, -1:])))))
  return {"full": valid.all(1), "turn_deg": dh, "decel": speed[:, 0] - speed[:, -1],
          "speed": speed[:, -1], "speed_hist": speed,
          "future_ok": fut_valid.all(1),
          "turn_8s": np.where(fut_valid, fut_turn, 0.0).max(1) > 35.0,
          "moves_3s": np.where(fut_valid[:, :30], fut_speed[:, :30], 0.0).max(1) > 1.0}


def measure_history_leakage(paths) -> dict:
  """Counts over all agents with a full 1 s history. Returns a dict of results (see module)."""
  n = {}

  def add(key, yes: bool):
    c = n.setdefault(key, [0, 0])
    c[0] += int(yes)
    c[1] += 1

  speeds = {}
  for f, rec in _read(paths):
    cue = history_cues(f)
    for slot_str, lab in rec["agents"].items():
      a = int(slot_str)
      if not cue["full"][a]:
        continue
      hist_turn = cue["turn_deg"][a] > HISTORY_TURN_DEG
      hist_decel = cue["decel"][a] > HISTORY_DECEL
      stopped = cue["speed"][a] < 0.3
      plain = not hist_turn and not hist_decel and cue["speed"][a] > 2.0
      if lab["class"] == "vehicle":
        speeds.setdefault(rec["scene"]["weather"], []).append(cue["speed"][a])
        for q, shown in (("turn", hist_turn), ("u_turn", hist_turn), ("slow_down", hist_decel),
                         ("stop", stopped or hist_decel)):
          if lab[q] == "YES":
            add(f"{q}: decided by history", shown)
        straight = cue["turn_deg"][a] < 5.0 and cue["speed"][a] > 1.0
        if straight and lab["emergency_vehicle"] == "NO":
          add(f"turn in 3 s | straight history, signal={lab['signal']}", lab["turn"] == "YES")
          add("turn in 3 s | straight history", lab["turn"] == "YES")
          if cue["future_ok"][a]:
            add(f"turn in 8 s | straight history, signal={lab['signal']}", cue["turn_8s"][a])
        if plain and lab["emergency_vehicle"] == "NO":
          add(f"slow_down | plain history, signal={lab['signal']}", lab["slow_down"] == "YES")
          add("slow_down | plain history", lab["slow_down"] == "YES")
        if stopped and cue["speed_hist"][a].max() < 0.3 and cue["future_ok"][a]:
          add(f"moves within 3 s | still for 1 s, signal={lab['signal']}", cue["moves_3s"][a])
      elif lab["class"] == "pedestrian":
        if lab["cross"] == "YES":
          add("cross: decided by history (already moving)", not stopped)
        if stopped:
          add("cross | standing still at the current step", lab["cross"] == "YES")
  out = {k: {"rate": v[0] / max(v[1], 1), "count": v[1]} for k, v in sorted(n.items())}
  out["mean vehicle speed by weather (m/s)"] = {w: float(np.mean(s)) for w, s in sorted(speeds.items())}
  return out


def format_table(result: dict) -> str:
  lines = [f"{'quantity (synthetic data)':62s} {'rate':>6s} {'count':>6s}"]
  for k, v in result.items():
    if "rate" in v:
      lines.append(f"{k:62s} {v['rate']:6.2f} {v['count']:6d}")
  for w, s in result.get("mean vehicle speed by weather (m/s)", {}).items():
    lines.append(f"{'mean vehicle speed at the current step, ' + w:62s} {s:6.2f}")
  return "\n".join(lines)


TRAJECTORY_TYPES = ("stationary", "straight", "left_turn", "right_turn", "u_turn")


def trajectory_type(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, valid: np.ndarray) -> str:
  """Coarse WOMD-style class of one agent's whole 9.1 s track ([G,2], [G], [G], [G] bool)."""
  idx = np.flatnonzero(valid)
  if len(idx) < 2:
    return "stationary"
  disp = float(np.linalg.norm(xy[idx[-1]] - xy[idx[0]]))
  if disp < 5.0 and speed[idx].max() < 2.0:
    return "stationary"
  dh = np.degrees(np.angle(np.exp(1j * (heading[idx[-1]] - heading[idx[0]]))))
  unwrapped = np.degrees(np.unwrap(heading[idx]) - heading[idx[0]])
  if np.abs(unwrapped).max() > 150.0:
    return "u_turn"
  if dh > 35.0:
    return "left_turn"
  if dh < -35.0:
    return "right_turn"
  return "straight"


def trajectory_mix(examples, targets_only: bool = True) -> dict:
  """Fraction of each TRAJECTORY_TYPES over (features, hidden) pairs' agents (targets only by
  default, as WOMD's statistics are quoted for tracks_to_predict)."""
  counts = dict.fromkeys(TRAJECTORY_TYPES, 0)
  for f, _ in examples:
    xy = np.stack([np.concatenate([f[f"state/{s}/{k}"] for s in ("past", "current", "future")], 1)
                   for k in ("x", "y")], -1)
    cat = lambda k: np.concatenate([f[f"state/{s}/{k}"] for s in ("past", "current", "future")], 1)
    heading, speed, valid = cat("bbox_yaw"), cat("speed"), cat("valid").astype(bool)
    rows = np.flatnonzero(f["state/tracks_to_predict"] == 1 if targets_only else f["state/type"] > 0)
    for a in rows:
      counts[trajectory_type(xy[a], heading[a], speed[a], valid[a])] += 1
  total = max(sum(counts.values()), 1)
  return {k: v / total for k, v in counts.items()} | {"count": total}


def _examples(paths):
  """(features, hidden) pairs with every WOMD key, for trajectory_mix."""
  import tensorflow as tf

  for path in paths:
    records = iter(hidden_lib.read_hidden(path))
    ds = tf.data.TFRecordDataset(path).batch(32).map(
        lambda r: tf.io.parse_example(r, womd_spec.parsing_spec()))
    for batch in ds:
      b = {k: v.numpy() for k, v in batch.items()}
      for i in range(b["scenario/id"].shape[0]):
        yield {k: v[i] for k, v in b.items()}, next(records)


def main(argv=None) -> None:
  """python -m pnf_jax.data.synthetic.measure 'DIR/validation.tfrecord-?????-of-?????'"""
  import argparse
  import glob

  p = argparse.ArgumentParser(description="History leakage and trajectory mix of synthetic shards.")
  p.add_argument("pattern", help="shard glob (quote it)")
  args = p.parse_args(argv)
  paths = sorted(x for x in glob.glob(args.pattern) if not x.endswith(hidden_lib.HIDDEN_SUFFIX))
  if not paths:
    raise SystemExit(f"no shards match {args.pattern!r}")
  print(format_table(measure_history_leakage(paths)))
  mix = trajectory_mix(_examples(paths))
  print(f"\ntrajectory mix of tracks_to_predict over the 9.1 s (synthetic, {mix.pop('count')} tracks)")
  for k, v in mix.items():
    print(f"  {k:12s} {v:6.3f}")


if __name__ == "__main__":
  main()
