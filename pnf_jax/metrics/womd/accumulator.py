"""Streaming WOMD metrics: pool per-group records over batches, devices and hosts.

Every official number is a pooled mean over groups (minADE, minFDE, miss rate, overlap rate)
or an AP over pooled samples (mAP, soft mAP) per (object type, step configuration), so the
accumulator keeps the per-group records of the valid groups (a few dozen bytes each; 44k
scenarios x 8 targets is ~20 MB) and reduces only when asked. Keeping the records (not running
sums) is what lets `result` evaluate any subset of scenarios (the hardest split, jackknife
standard errors) and makes merging exact: concatenation, in any order.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import numpy as np

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd.average_precision import (average_precision,
                                               leave_block_out_average_precisions)
from pnf_jax.metrics.womd.groups import GroupRecords

_FIELDS = tuple(f.name for f in dataclasses.fields(GroupRecords) if f.name != "valid")

# The pooled-mean metrics: (record field, the field marking the groups it counts; None = every
# group of the type).
MEAN_METRICS = {"minADE": ("min_ade", "min_ade_valid"), "minFDE": ("min_fde", "min_fde_valid"),
                "MissRate": ("miss", "has_result"), "OverlapRate": ("overlap", None)}
# The AP metrics: metric -> soft (SoftmAP keeps the modes the soft rule keeps, not all).
AP_METRICS = {"mAP": False, "SoftmAP": True}


def _exact_mean(values: np.ndarray) -> float:
  """Mean in float64, summed in sorted order so it does not depend on the record order."""
  if values.size == 0:
    return 0.0  # the op reports 0.0, not NaN, for an empty breakdown
  return float(np.sum(np.sort(values.astype(np.float64))) / values.size)


class MotionMetricsAccumulator:
  """Pools `GroupRecords` of many batches; `result()` gives the official breakdown dict."""

  def __init__(self, config: cfg.MotionMetricsConfig | None = None):
    self.config = config or cfg.challenge_config()
    self._chunks: list[dict[str, np.ndarray]] = []
    self._scenario_ids: list[str] = []
    self._scenario_index: dict[str, int] = {}

  # ---- building -------------------------------------------------------------------------
  def add(self, records: GroupRecords, scenario_ids: Sequence[str],
          scenario_valid=None) -> None:
    """Adds one batch of records ([B,M,...], numpy or jax arrays; pulled to the host).

    Args:
      records: output of `groups.group_records` for B scenario rows.
      scenario_ids: B scenario ids (strings), one per row.
      scenario_valid: optional [B] bool; False rows (eval padding) are ignored.
    """
    host = {name: np.asarray(getattr(records, name)) for name in ("valid",) + _FIELDS}
    b = host["valid"].shape[0]
    if len(scenario_ids) != b:
      raise ValueError(f"{len(scenario_ids)} scenario ids for {b} rows")
    keep_row = np.ones(b, bool) if scenario_valid is None else np.asarray(scenario_valid, bool)
    rows = np.array([self._index_of(s) if keep_row[i] else -1
                     for i, s in enumerate(scenario_ids)], np.int64)
    m = host["valid"].shape[1]
    keep = host["valid"] & keep_row[:, None]
    chunk = {name: host[name][keep] for name in _FIELDS}
    chunk["scenario"] = np.broadcast_to(rows[:, None], (b, m))[keep]
    self._chunks.append(chunk)

  def _index_of(self, scenario_id: str) -> int:
    if scenario_id not in self._scenario_index:
      self._scenario_index[scenario_id] = len(self._scenario_ids)
      self._scenario_ids.append(scenario_id)
    return self._scenario_index[scenario_id]

  def merge(self, other: "MotionMetricsAccumulator") -> "MotionMetricsAccumulator":
    """Adds another accumulator's records (another shard, device or host) to this one."""
    if other.config != self.config:
      raise ValueError("cannot merge accumulators with different metric configs")
    remap = np.array([self._index_of(s) for s in other._scenario_ids] + [-1], np.int64)
    for chunk in other._chunks:
      chunk = dict(chunk)
      chunk["scenario"] = remap[chunk["scenario"]]
      self._chunks.append(chunk)
    return self

  @classmethod
  def merged(cls, parts: Iterable["MotionMetricsAccumulator"]) -> "MotionMetricsAccumulator":
    parts = list(parts)
    out = cls(parts[0].config if parts else None)
    for p in parts:
      out.merge(p)
    return out

  def subset(self, scenario_ids: Sequence[str]) -> "MotionMetricsAccumulator":
    """A new accumulator of these scenarios' records only (each must be present)."""
    missing = [s for s in scenario_ids if s not in self._scenario_index]
    if missing:
      raise ValueError(f"{len(missing)} scenarios are not in this accumulator, e.g. "
                       f"{missing[0]!r}")
    out = MotionMetricsAccumulator(self.config)
    remap = np.full(len(self._scenario_ids) + 1, -1, np.int64)
    for s in scenario_ids:
      remap[self._scenario_index[s]] = out._index_of(s)
    recs = self.records()
    recs["scenario"] = remap[recs["scenario"]]
    keep = recs["scenario"] >= 0
    out._chunks.append({n: v[keep] for n, v in recs.items()})
    return out

  # ---- reading --------------------------------------------------------------------------
  @property
  def scenario_ids(self) -> list[str]:
    return list(self._scenario_ids)

  def records(self) -> dict[str, np.ndarray]:
    """All pooled group records, flattened to [G,...] (`scenario` indexes `scenario_ids`)."""
    names = _FIELDS + ("scenario",)
    if not self._chunks:
      return self._empty_records()
    if len(self._chunks) > 1:  # consolidate once; later calls reuse it
      recs = {n: np.concatenate([ch[n] for ch in self._chunks]) for n in names}
      valid = recs["scenario"] >= 0
      self._chunks = [{n: v[valid] for n, v in recs.items()}]
    return dict(self._chunks[0])

  def _empty_records(self) -> dict[str, np.ndarray]:
    c, r = len(self.config.step_configurations), self.config.max_predictions
    f32, i64 = np.float32, np.int64
    shapes = {"object_type": ((0,), i64), "trajectory_type": ((0,), i64),
              "scenario": ((0,), i64), "mode_score": ((0, r), f32),
              "mode_valid": ((0, r), bool), "mode_tp": ((0, c, r), bool),
              "mode_soft_keep": ((0, c, r), bool), "min_ade": ((0, c), f32),
              "min_fde": ((0, c), f32)}
    return {n: np.zeros(*shapes.get(n, ((0, c), bool))) for n in _FIELDS + ("scenario",)}

  def save(self, path: str) -> None:
    """Writes the per-group records and scenario ids to an .npz (reload with `load`)."""
    recs = self.records()
    np.savez_compressed(path, scenario_ids=np.array(self._scenario_ids, dtype=str), **recs)

  @classmethod
  def load(cls, path: str, config: cfg.MotionMetricsConfig | None = None
           ) -> "MotionMetricsAccumulator":
    data = np.load(path)
    out = cls(config)
    for s in data["scenario_ids"].tolist():
      out._index_of(s)
    out._chunks.append({n: data[n] for n in _FIELDS + ("scenario",)})
    return out

  def result(self, scenario_ids: Iterable[str] | None = None) -> dict[str, dict[str, float]]:
    """The official breakdowns (and `leaderboard`), optionally over a subset of scenarios.

    Returns:
      {"TYPE_VEHICLE_5": {"minADE": ..., "minFDE": ..., "MissRate": ..., "OverlapRate": ...,
      "mAP": ..., "SoftmAP": ...}, ..., "leaderboard": {...}}. A type with no group gets -1
      for every metric, as the op reports it.
    """
    recs = self.records()
    if scenario_ids is not None:
      wanted = np.array([self._scenario_index[s] for s in scenario_ids
                         if s in self._scenario_index], np.int64)
      keep = np.isin(recs["scenario"], wanted)
      recs = {n: v[keep] for n, v in recs.items()}
    out = {}
    for type_name, type_id in cfg.REPORTED_TYPES:
      of_type = recs["object_type"] == type_id
      for c, step in enumerate(self.config.step_configurations):
        name = f"TYPE_{type_name}_{step.measurement_step}"
        out[name] = (_breakdown(recs, of_type, c) if of_type.any()
                     else {m: -1.0 for m in cfg.METRIC_NAMES})
    out["leaderboard"] = leaderboard_average(out, self.config)
    return out

  def _records_of(self, scenario_ids: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The records of `scenario_ids`' groups and, per group, its scenario's position there."""
    recs = self.records()
    position = np.full(len(self._scenario_ids) + 1, -1, np.int64)  # [-1] for unknown ids
    position[[self._scenario_index.get(s, -1) for s in scenario_ids]] = np.arange(
        len(scenario_ids))
    pos = position[recs["scenario"]]
    return {k: v[pos >= 0] for k, v in recs.items()}, pos[pos >= 0]

  def leave_one_out_means(self, scenario_ids: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    """The mean metrics over `scenario_ids` with each one of them left out, in closed form.

    Equal (to float rounding) to `result(ids without ids[i])` for every i, but from one pass:
    each breakdown is a pooled sum / count, so leaving a scenario out subtracts its own sum
    and count. A type whose groups all lie in the left-out scenario drops out of the
    leaderboard average, as in `result`; a breakdown with no group left gives -1.

    Returns:
      {breakdown (as in `result`, "leaderboard" included): {metric in MEAN_METRICS: [n]}}.
    """
    n = len(scenario_ids)
    recs, pos = self._records_of(scenario_ids)

    def without_each(weights):  # [G] -> [n]: the total minus each scenario's share
      per = np.bincount(pos, weights=weights, minlength=n)
      return per.sum() - per

    out: dict[str, dict[str, np.ndarray]] = {}
    per_type = {m: [] for m in MEAN_METRICS}
    present = []
    for type_name, type_id in cfg.REPORTED_TYPES:
      of_type = recs["object_type"] == type_id
      has_groups = without_each(of_type.astype(np.float64)) > 0  # [n]
      present.append(has_groups)
      steps = {m: [] for m in MEAN_METRICS}
      for c, step in enumerate(self.config.step_configurations):
        values = {}
        for metric, (field, valid) in MEAN_METRICS.items():
          counted = _counted(recs, of_type, valid, c)
          total = without_each(np.where(counted, recs[field][:, c].astype(np.float64), 0.0))
          count = without_each(counted.astype(np.float64))
          mean = np.where(count > 0, total / np.maximum(count, 1.0), 0.0)  # empty: 0, as result
          values[metric] = np.where(has_groups, mean, -1.0)
          steps[metric].append(values[metric])
        out[f"TYPE_{type_name}_{step.measurement_step}"] = values
      for m in MEAN_METRICS:
        per_type[m].append(np.mean(steps[m], axis=0))
    out["leaderboard"] = _replicate_leaderboard(per_type, present)
    return out

  def leave_block_out_aps(self, scenario_ids: Sequence[str], block: np.ndarray,
                          num_blocks: int) -> dict[str, dict[str, np.ndarray]]:
    """mAP and SoftmAP over `scenario_ids` with each block of them left out, in one pass.

    Equal (to float32 rounding) to `result(ids not in block j)` for every block j, as
    `leave_one_out_means` is for the mean metrics; a type or bucket with no group left drops
    out as it does there.

    Args:
      scenario_ids: the n scenarios; block: [n] int in [0, num_blocks), the block of each.

    Returns:
      {breakdown (as in `result`, "leaderboard" included): {"mAP", "SoftmAP": [num_blocks]}}.
    """
    recs, pos = self._records_of(scenario_ids)
    group_block = np.asarray(block, np.int64)[pos]  # [G]

    def left(mask):  # [G] bool -> [J]: how many of the masked groups remain without each block
      return mask.sum() - np.bincount(group_block[mask], minlength=num_blocks)

    out: dict[str, dict[str, np.ndarray]] = {}
    per_type = {m: [] for m in AP_METRICS}
    present = []
    for type_name, type_id in cfg.REPORTED_TYPES:
      of_type = recs["object_type"] == type_id
      has_groups = left(of_type) > 0
      present.append(has_groups)
      steps = {m: [] for m in AP_METRICS}
      for c, step in enumerate(self.config.step_configurations):
        miss_ok = _counted(recs, of_type, MEAN_METRICS["MissRate"][1], c)
        values = {}
        for metric, soft in AP_METRICS.items():
          ap = _leave_block_out_mean_ap(recs, miss_ok, c, soft, group_block, num_blocks, left)
          values[metric] = np.where(has_groups, ap.astype(np.float32), -1.0)
          steps[metric].append(values[metric])
        out[f"TYPE_{type_name}_{step.measurement_step}"] = values
      for m in AP_METRICS:
        per_type[m].append(np.mean(steps[m], axis=0))
    out["leaderboard"] = _replicate_leaderboard(per_type, present)
    return out

  def per_scenario(self) -> dict[str, np.ndarray]:
    """Per-scenario means of the group metrics, pooled over the scenario's groups.

    Returns:
      {"scenario_id": [S] str, "num_groups": [S], and for each of minADE, minFDE, MissRate,
      OverlapRate: [S, C] float64 (NaN where the scenario has no sample at that step) plus
      "<metric>_mean": [S], the mean over the C steps of the available values.}
    """
    recs = self.records()
    s = len(self._scenario_ids)
    c = len(self.config.step_configurations)
    out = {"scenario_id": np.array(self._scenario_ids, dtype=object),
           "num_groups": np.bincount(recs["scenario"], minlength=s)}
    for metric, (value, valid) in MEAN_METRICS.items():
      v = recs[value].astype(np.float64)
      ok = np.ones_like(v, bool) if valid is None else recs[valid]
      table = np.full((s, c), np.nan)
      for j in range(c):
        total = np.bincount(recs["scenario"], weights=np.where(ok[:, j], v[:, j], 0), minlength=s)
        count = np.bincount(recs["scenario"], weights=ok[:, j], minlength=s)
        with np.errstate(invalid="ignore", divide="ignore"):
          table[:, j] = np.where(count > 0, total / np.maximum(count, 1), np.nan)
      out[metric] = table
      counts = np.sum(~np.isnan(table), axis=1)
      out[f"{metric}_mean"] = np.where(
          counts > 0, np.nansum(table, axis=1) / np.maximum(counts, 1), np.nan)
    return out

  def write_per_scenario(self, path: str) -> None:
    """Writes `per_scenario()` as CSV: scenario_id, num_groups, <metric>_<step>, ..."""
    table = self.per_scenario()
    steps = [s.measurement_step for s in self.config.step_configurations]
    metrics = ("minADE", "minFDE", "MissRate", "OverlapRate")
    header = ["scenario_id", "num_groups"] + [f"{m}_{s}" for m in metrics for s in steps]
    with open(path, "w", encoding="utf-8") as f:
      f.write(",".join(header) + "\n")
      for i, sid in enumerate(table["scenario_id"]):
        cells = [str(sid), str(int(table["num_groups"][i]))]
        cells += ["" if np.isnan(v) else repr(float(v)) for m in metrics for v in table[m][i]]
        f.write(",".join(cells) + "\n")


def _breakdown(recs, of_type, c) -> dict[str, float]:
  """The six metrics of one (object type, step configuration)."""
  values = {metric: _exact_mean(recs[value][_counted(recs, of_type, valid, c), c])
            for metric, (value, valid) in MEAN_METRICS.items()}
  miss_ok = _counted(recs, of_type, MEAN_METRICS["MissRate"][1], c)
  values.update({metric: _mean_ap(recs, miss_ok, c, soft) for metric, soft in AP_METRICS.items()})
  # The op returns float32.
  return {k: float(np.float32(v)) for k, v in values.items()}


def _counted(recs, of_type: np.ndarray, valid: str | None, c: int) -> np.ndarray:
  """[G] bool: the groups of the type that a mean metric counts at step configuration c."""
  return of_type if valid is None else of_type & recs[valid][:, c]


def _mean_ap(recs, counted, c, soft: bool) -> float:
  """Mean AP over the trajectory-type buckets that have at least one sample."""
  aps = []
  for bucket in range(cfg.NUM_TRAJECTORY_TYPES):
    groups = counted & (recs["trajectory_type"] == bucket)
    if not groups.any():
      continue
    score = recs["mode_score"][groups]  # [g,R]
    tp = recs["mode_tp"][groups, c]  # [g,R]
    take = recs["mode_soft_keep"][groups, c] if soft else recs["mode_valid"][groups]
    if not take.any():
      continue
    aps.append(average_precision(score[take], tp[take], int(groups.sum())))
  return float(np.mean(aps)) if aps else 0.0


def _replicate_leaderboard(per_type: dict[str, list[np.ndarray]], present: list[np.ndarray]
                           ) -> dict[str, np.ndarray]:
  """`leaderboard_average` of replicates: per_type {metric: [types] of [J] horizon means},
  present [types] of [J] bool (the type has a group left) -> {metric: [J]}."""
  present = np.array(present)
  num_present = present.sum(0)
  return {m: np.where(num_present > 0, np.sum(np.where(present, values, 0.0), 0)
                      / np.maximum(num_present, 1), -1.0) for m, values in per_type.items()}


def _leave_block_out_mean_ap(recs, counted, c, soft: bool, group_block, num_blocks, left
                             ) -> np.ndarray:
  """`_mean_ap` with each block of groups left out: [J] (0 where no bucket is left)."""
  total, buckets = np.zeros(num_blocks), np.zeros(num_blocks)
  for bucket in range(cfg.NUM_TRAJECTORY_TYPES):
    groups = counted & (recs["trajectory_type"] == bucket)
    if not groups.any():
      continue
    take = recs["mode_soft_keep"][groups, c] if soft else recs["mode_valid"][groups]  # [g,R]
    if not take.any():
      continue
    sample_block = np.broadcast_to(group_block[groups][:, None], take.shape)[take]
    num_gt = left(groups)
    ap = leave_block_out_average_precisions(recs["mode_score"][groups][take],
                                            recs["mode_tp"][groups, c][take], sample_block,
                                            num_gt)
    # As `_mean_ap`: a bucket counts where a group and a taken sample are left.
    counts = (num_gt > 0) & (take.sum() - np.bincount(sample_block, minlength=num_blocks) > 0)
    total += np.where(counts, ap, 0.0)
    buckets += counts
  return np.where(buckets > 0, total / np.maximum(buckets, 1), 0.0)


def leaderboard_average(breakdowns: dict[str, dict[str, float]],
                        config: cfg.MotionMetricsConfig | None = None) -> dict[str, float]:
  """The challenge's headline numbers: mean over the 3 horizons, then over present types.

  A type the op reported as -1 (no prediction group) is left out of the type average.
  """
  config = config or cfg.challenge_config()
  out = {}
  for metric in cfg.METRIC_NAMES:
    per_type = []
    for type_name, _ in cfg.REPORTED_TYPES:
      vals = [breakdowns[f"TYPE_{type_name}_{s.measurement_step}"][metric]
              for s in config.step_configurations]
      if all(v != -1.0 for v in vals):
        per_type.append(float(np.mean(vals)))
    out[metric] = float(np.mean(per_type)) if per_type else -1.0
  return out
