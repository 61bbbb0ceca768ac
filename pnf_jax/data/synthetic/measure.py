"""Measurements of a synthetic dataset: what the history reveals, and the trajectory mix.

How much of the hidden 3 s intention one second of history already reveals:

`measure_history_leakage(shard_paths)` reads synthetic shards as a history-only model sees them
(the WOMD tf.Example states, steps 0..10) beside their hidden answers, and returns, per
intention, how often a YES is already decided by the history (a turn already under way, a
deceleration already visible, already stopped), plus conditional rates that show what the
hidden variables add (a turn signal or brake lights on a vehicle whose history is still plain,
a pedestrian standing at the kerb). Pure numpy over parsed records.

How much the hidden variables decide the future of the targets:

`measure_hidden_effect(examples)` looks at the tracks_to_predict (all of them, and the first
`DEMO_TARGETS` in slot order, the ones the demo trains on) and returns (1) per 3 s intention
(turn, slow_down, stop, cross) how often it happens without being visible in the 1 s history,
and (2) how much knowing the hidden answers moves the 3/5/8 s future beyond what a coarse
history says: the leave-one-out mean future displacement of targets with the same coarse
history, fitted per class by a ridge regression on history features (speed, speed changes,
heading changes over 1 s), is compared with the same regression given the hidden answers too
(one-hot, and one-hot times speed), both by 5-fold held-out error.
"""

from __future__ import annotations

import argparse
import glob

import numpy as np
import tensorflow as tf

from pnf_jax.data import womd_spec
from pnf_jax.data.synthetic import agents, behaviour, maps, scene, writer
from pnf_jax.data.synthetic import config as config_lib
from pnf_jax.data.synthetic import hidden as hidden_lib

HISTORY_TURN_DEG = 10.0  # heading change over the 1 s history that reveals a turn under way
HISTORY_DECEL = 1.0  # m/s^2 mean deceleration over the history that reveals a slow-down


def _read(paths):
  spec = womd_spec.parsing_spec()
  keep = ["scenario/id", "state/type", "state/tracks_to_predict"] + [
      f"state/{span}/{k}" for span in ("past", "current", "future")
      for k in ("x", "y", "bbox_yaw", "speed", "valid")]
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
    for slot_str, lab in rec["agents_future_oracle"].items():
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


DEMO_TARGETS = 4  # the demo's data.num_targets: the first 4 tracks_to_predict by slot
HORIZONS_S = (3, 5, 8)
# Answers that make up an agent's hidden plan (signals and the 3 s intentions).
PLAN_QUESTIONS = {"vehicle": ("signal", "keep_forward", "slow_down", "turn", "u_turn", "stop"),
                  "cyclist": ("keep_forward", "slow_down", "turn", "u_turn", "stop"),
                  "pedestrian": ("cross", "walk_sidewalk", "turn", "stop", "waiting")}


def _history_features(speed_hist: np.ndarray, yaw_hist: np.ndarray) -> np.ndarray:
  """What a history-only regression sees: speed, its changes and the heading changes (1 s)."""
  v = speed_hist[-1]
  dv1, dv05 = v - speed_hist[0], v - speed_hist[-6]
  dh = lambda k: np.angle(np.exp(1j * (yaw_hist[-1] - yaw_hist[-1 - k])))
  dh1, dh05 = dh(10), dh(5)
  return np.array([1.0, v, v * v, dv1, dv05, dv1 * v, dh1, dh05, dh1 * v, dh05 * v,
                   float(v < 0.3)])


def _cv_error(x: np.ndarray, y: np.ndarray, folds: int = 5, ridge: float = 1.0) -> np.ndarray:
  """[M] held-out Euclidean error of a ridge regression y [M,2] ~ x [M,D] (k-fold, fixed split)."""
  m = len(x)
  fold = np.arange(m) % folds
  err = np.zeros(m)
  scale = np.maximum(np.abs(x).max(0), 1e-6)
  xs = x / scale
  for k in range(folds):
    tr, te = fold != k, fold == k
    a = xs[tr].T @ xs[tr] + ridge * np.eye(x.shape[1])
    w = np.linalg.solve(a, xs[tr].T @ y[tr])
    err[te] = np.linalg.norm(xs[te] @ w - y[te], axis=-1)
  return err


def intention_shown_by_history(q: str, cls: str, speed_hist: np.ndarray, turn_deg: float) -> bool:
  """Whether 1 s of history already shows a YES of intention q (see HISTORY_* thresholds)."""
  v, decel = float(speed_hist[-1]), float(speed_hist[0] - speed_hist[-1])
  if q == "turn":
    return turn_deg > HISTORY_TURN_DEG
  if q == "slow_down":
    return decel > HISTORY_DECEL
  if q == "stop":  # already stopped, or the history's deceleration reaches a stop within 3 s
    return v < 0.3 or (decel > 0.3 and v - 3.0 * decel < 0.5)
  if q == "cross":  # a pedestrian already walking (into the road or towards it)
    return v > 0.3
  raise ValueError(q)


def measure_hidden_effect(examples) -> dict:
  """The targets' intentions hidden from the history, and the future displacement explained by
  the hidden answers (see the module docstring). `examples`: (features, hidden record) pairs."""
  c = womd_spec.CURRENT_INDEX
  rows = []  # per target: dict
  for f, rec in examples:
    cat = lambda k: np.concatenate([f[f"state/{s}/{k}"] for s in ("past", "current", "future")], 1)
    x, y, yaw, speed = cat("x"), cat("y"), cat("bbox_yaw"), cat("speed")
    valid = cat("valid").astype(bool)
    slots = [a for a in np.flatnonzero(f["state/tracks_to_predict"] == 1) if valid[a, c]]
    for rank, a in enumerate(slots):
      lab = rec["agents_future_oracle"].get(str(int(a)))
      if lab is None or not valid[a, :c + 1].all():
        continue
      dh = float(np.degrees(np.angle(np.exp(1j * (yaw[a, c] - yaw[a, 0])))))
      ch, sh = np.cos(yaw[a, c]), np.sin(yaw[a, c])
      fut = {}
      for h in HORIZONS_S:
        t = c + 10 * h
        if valid[a, t]:
          ex, ey = x[a, t] - x[a, c], y[a, t] - y[a, c]
          fut[h] = np.array([ex * ch + ey * sh, ey * ch - ex * sh])  # agent frame at the current step
      cls = lab["class"]
      rows.append({"cls": cls, "demo": rank < DEMO_TARGETS, "lab": lab, "fut": fut,
                   "hist": _history_features(speed[a, :c + 1], yaw[a, :c + 1]),
                   "plan": tuple(f"{q}={lab.get(q, '')}" for q in PLAN_QUESTIONS[cls]),
                   "speed_hist": speed[a, :c + 1], "turn_deg": abs(dh)})
  out = {}
  for subset, pick in (("all targets", lambda r: True), ("demo targets", lambda r: r["demo"])):
    sel = [r for r in rows if pick(r)]
    res = {"count": len(sel), "class mix": {k: sum(r["cls"] == k for r in sel) / max(len(sel), 1)
                                             for k in ("vehicle", "pedestrian", "cyclist")}}
    hidden_any = 0
    for q in ("turn", "slow_down", "stop", "cross"):
      yes = hid = 0
      for r in sel:
        lab = r["lab"]
        happens = lab.get(q) == "YES" or (q == "turn" and lab.get("u_turn") == "YES")
        if q == "turn" and r["cls"] == "pedestrian":
          continue  # a pedestrian's turn is a path corner, not a manoeuvre
        if not happens:
          continue
        yes += 1
        hid += not intention_shown_by_history(q, r["cls"], r["speed_hist"], r["turn_deg"])
      res[f"{q}: YES"] = yes / max(len(sel), 1)
      res[f"{q}: YES and not shown by the history"] = hid / max(len(sel), 1)
    for r in sel:
      lab = r["lab"]
      hidden_any += any(
          (lab.get(q) == "YES" or (q == "turn" and lab.get("u_turn") == "YES"))
          and not (q == "turn" and r["cls"] == "pedestrian")
          and not intention_shown_by_history(q, r["cls"], r["speed_hist"], r["turn_deg"])
          for q in ("turn", "slow_down", "stop", "cross"))
    res["any intention YES and not shown by the history"] = hidden_any / max(len(sel), 1)
    for h in HORIZONS_S:
      e_hist, e_plan = [], []
      for cls in ("vehicle", "pedestrian", "cyclist"):
        have = [r for r in sel if h in r["fut"] and r["cls"] == cls]
        if len(have) < 30:
          continue
        y = np.stack([r["fut"][h] for r in have])
        xh = np.stack([r["hist"] for r in have])
        words = sorted({w for r in have for w in r["plan"]})
        onehot = np.array([[w in r["plan"] for w in words] for r in have], float)
        xp = np.concatenate([xh, onehot, onehot * xh[:, 1:2]], 1)
        e_hist.append(_cv_error(xh, y))
        e_plan.append(_cv_error(xp, y))
      if not e_hist:
        continue
      e_hist, e_plan = np.concatenate(e_hist), np.concatenate(e_plan)
      res[f"{h}s error, history only (m)"] = float(np.mean(e_hist))
      res[f"{h}s error, history + hidden (m)"] = float(np.mean(e_plan))
      res[f"{h}s error reduction by the hidden answers"] = float(
          1.0 - np.mean(e_plan) / max(np.mean(e_hist), 1e-9))
    out[subset] = res
  return out


def format_effect_table(result: dict) -> str:
  lines = []
  for subset, res in result.items():
    mix = ", ".join(f"{k} {v:.2f}" for k, v in res["class mix"].items())
    lines.append(f"\n{subset} (synthetic, {res['count']} tracks; {mix})")
    for k, v in res.items():
      if k not in ("count", "class mix"):
        lines.append(f"  {k:58s} {v:7.3f}")
  return "\n".join(lines)


def counterfactual_effect(num_scenarios: int = 100, seed: int = 0, cfg=None) -> dict:
  """How far the hidden plans move the future, by re-simulating each scene with every decision
  agent's other plan (the same draws: agents.sample_agents(counterfactual=True)).

  Returns, per plan kind ("junction": turn or go straight, "lane_change", "driveway",
  "slow_down", "kerb": cross or wait, "pull_out"), the count, the largest history difference
  (90th percentile, m; 0 when the plan is hidden from the 1 s history) and the mean displacement between the two
  futures at 3, 5 and 8 s. In-process; no sensor model (all agents)."""
  cfg = cfg or config_lib.get_synthetic_config()
  c = womd_spec.CURRENT_INDEX
  gaps = {}
  for i in range(num_scenarios):
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(7, i))
    runs = []
    for cf in (False, True):
      rng = np.random.default_rng(ss)
      kind = scene._weighted(rng, cfg.map_weights)
      m = maps.sample_map(rng, kind, cfg)
      weather = scene._weighted(rng, cfg.weather_weights)
      tod = scene._weighted(rng, cfg.time_of_day_weights)
      spec, meta = agents.sample_agents(rng, m, cfg, weather, tod, counterfactual=cf)
      runs.append((meta, behaviour.simulate(spec, m, womd_spec.NUM_STEPS, cfg.warmup_steps)))
    (meta, ro), (_, ro_cf) = runs
    for a in np.flatnonzero(meta.decision):
      g = gaps.setdefault(str(meta.plan[a]), {"history": [], **{h: [] for h in HORIZONS_S}})
      g["history"].append(float(np.abs(ro.xy[a, :c + 1] - ro_cf.xy[a, :c + 1]).max()))
      for h in HORIZONS_S:
        g[h].append(float(np.linalg.norm(ro.xy[a, c + 10 * h] - ro_cf.xy[a, c + 10 * h])))
  return {k: {"count": len(v["history"]), "history p90 (m)": float(np.percentile(v["history"], 90)),
              **{f"{h}s mean gap (m)": float(np.mean(v[h])) for h in HORIZONS_S}}
          for k, v in sorted(gaps.items())}


def target_plan_mix(num_scenarios: int = 100, seed: int = 0, cfg=None) -> dict:
  """Share of each hidden-plan kind ("" none) among all tracks_to_predict and among the first
  DEMO_TARGETS by slot, over generated scenarios (in-process)."""
  cfg = cfg or config_lib.get_synthetic_config()
  counts = {"all targets": {}, "demo targets": {}}
  for i in range(num_scenarios):
    sc = scene.sample_scenario(writer.scenario_seed("validation", seed, i), cfg, f"syn-m-{i}")
    for rank, plan in enumerate(sc.target_plans):
      for subset in ("all targets", "demo targets")[:1 + (rank < DEMO_TARGETS)]:
        counts[subset][plan or "none"] = counts[subset].get(plan or "none", 0) + 1
  return {k: {p: n / max(sum(v.values()), 1) for p, n in sorted(v.items())} for k, v in counts.items()}


def format_counterfactual_table(result: dict) -> str:
  lines = [f"{'plan (synthetic, both plans simulated)':40s} {'count':>6s} {'hist p90':>9s} "
           + " ".join(f"{f'{h}s gap':>8s}" for h in HORIZONS_S)]
  for k, v in result.items():
    lines.append(f"{k:40s} {v['count']:6d} {v['history p90 (m)']:9.3f} "
                 + " ".join(f"{v[f'{h}s mean gap (m)']:8.2f}" for h in HORIZONS_S))
  return "\n".join(lines)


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


def cue_precedes_behaviour(records) -> dict:
  """How often each present answer (the cue a camera shows) precedes its behaviour (the
  future oracle's answer), per (class, question) over the hidden records' answered agents:
  {key: {"said_yes", "happened", "p_happens_if_yes", "p_happens_if_no", "recall"}}."""
  pairs = {}
  for rec in records:
    for slot, said in rec["agents"].items():
      truth = rec["agents_future_oracle"][slot]
      for q, answer in said.items():
        if q != "class" and truth.get(q) in ("YES", "NO") and answer in ("YES", "NO"):
          pairs.setdefault(f"{said['class']} {q}", []).append((answer == "YES",
                                                               truth[q] == "YES"))
  out = {}
  for key, values in sorted(pairs.items()):
    said, happened = np.array(values, bool).T
    if not happened.any() and not said.any():
      continue
    out[key] = {"said_yes": int(said.sum()), "happened": int(happened.sum()),
                "p_happens_if_yes": float(happened[said].mean()) if said.any() else float("nan"),
                "p_happens_if_no": float(happened[~said].mean()) if (~said).any() else float("nan"),
                "recall": float(said[happened].mean()) if happened.any() else float("nan")}
  return out


def format_cue_table(result: dict) -> str:
  lines = [f"{'present answer -> behaviour within 3 s (synthetic)':36s} {'said YES':>8s} "
           f"{'happened':>8s} {'P(b|YES)':>8s} {'P(b|NO)':>8s} {'recall':>7s}"]
  for k, v in result.items():
    lines.append(f"{k:36s} {v['said_yes']:8d} {v['happened']:8d} {v['p_happens_if_yes']:8.2f} "
                 f"{v['p_happens_if_no']:8.2f} {v['recall']:7.2f}")
  return "\n".join(lines)


def _examples(paths):
  """(features, hidden) pairs with every WOMD key, for trajectory_mix."""
  for path in paths:
    records = iter(hidden_lib.read_hidden(path))
    ds = tf.data.TFRecordDataset(path).batch(32).map(
        lambda r: tf.io.parse_example(r, womd_spec.parsing_spec()))
    for batch in ds:
      b = {k: v.numpy() for k, v in batch.items()}
      for i in range(b["scenario/id"].shape[0]):
        yield {k: v[i] for k, v in b.items()}, next(records)


def main(argv=None) -> None:
  """python -m pnf_jax.data.synthetic.measure 'DIR/validation.tfrecord-?????-of-?????' [--counterfactual N]"""
  p = argparse.ArgumentParser(description="History leakage and trajectory mix of synthetic shards.")
  p.add_argument("pattern", help="shard glob (quote it)")
  p.add_argument("--counterfactual", type=int, default=0, metavar="N",
                 help="also generate N scenes, simulate each decision agent's other plan too, "
                      "and print how far the plans move the future")
  args = p.parse_args(argv)
  paths = sorted(x for x in glob.glob(args.pattern) if not x.endswith(hidden_lib.HIDDEN_SUFFIX))
  if not paths:
    raise SystemExit(f"no shards match {args.pattern!r}")
  print(format_table(measure_history_leakage(paths)))
  print(format_cue_table(cue_precedes_behaviour(
      r for path in paths for r in hidden_lib.read_hidden(path))))
  print(format_effect_table(measure_hidden_effect(_read(paths))))
  if args.counterfactual:
    print(f"\nhidden plans re-simulated both ways ({args.counterfactual} generated scenes)")
    print(format_counterfactual_table(counterfactual_effect(args.counterfactual)))
    for subset, mix in target_plan_mix(args.counterfactual).items():
      print(f"hidden-plan kinds of the {subset} (generated): "
            + ", ".join(f"{k} {v:.2f}" for k, v in mix.items()))
  mix = trajectory_mix(_examples(paths))
  print(f"\ntrajectory mix of tracks_to_predict over the 9.1 s (synthetic, {mix.pop('count')} tracks)")
  for k, v in mix.items():
    print(f"  {k:12s} {v:6.3f}")


if __name__ == "__main__":
  main()
