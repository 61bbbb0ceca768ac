"""Per-batch WOMD metric samples, one record per prediction group (array-generic, jittable).

`group_records(inputs, config, xp)` computes everything a group contributes to the official
metrics (shared/notes/METRICS.md A2-A6): its minADE / minFDE / miss / overlap samples for each
step configuration and its scored mAP samples. Pooling them (and the AP integration) is the
accumulator's job (`accumulator.py`), so batches and devices can be merged.

With `xp=numpy` this runs in float64, as the op does; with `xp=jax.numpy` under `jax.jit` it
runs in float32 unless jax_enable_x64 is set.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd import geometry as geo
from pnf_jax.metrics.womd.inputs import MotionInputs


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class GroupRecords:
  """What each prediction group contributes. C = step configurations, R = max_predictions.

  Attributes:
    valid: [B,M] bool, the group has at least one masked slot (else it is skipped).
    object_type: [B,M] int32, the highest-priority object type of the group's agents.
    trajectory_type: [B,M] int32, mAP bucket (RIGHT_U_TURN merged into RIGHT_TURN), -1 none.
    min_ade, min_fde: [B,M,C] float, with min_ade_valid / min_fde_valid [B,M,C] bool.
    miss: [B,M,C] bool, with has_result [B,M,C] bool (a mode had a hit/miss result; this is
      also "the group counts in the bucket's ground-truth total" for mAP).
    overlap: [B,M,C] bool (every valid group has a sample).
    mode_score: [B,M,R] float32, raw scores of the first R modes in input order.
    mode_valid: [B,M,R] bool, the mode exists (False for padding when K < R).
    mode_tp: [B,M,C,R] bool, the mAP sample of the mode is a true positive (the first hit in
      score order; later hits are false positives).
    mode_soft_keep: [B,M,C,R] bool, the mode gives a soft-mAP sample (later hits are dropped).
  """
  valid: Any
  object_type: Any
  trajectory_type: Any
  min_ade: Any
  min_ade_valid: Any
  min_fde: Any
  min_fde_valid: Any
  miss: Any
  has_result: Any
  overlap: Any
  mode_score: Any
  mode_valid: Any
  mode_tp: Any
  mode_soft_keep: Any


def _hi_dtype(xp):
  """The op's "double": float64 on numpy, the widest float jax allows under jit."""
  if xp is np:
    return np.float64
  return xp.float64 if jax.config.jax_enable_x64 else xp.float32


def _gather_agents(xp, arr, track_index):
  """arr [B,A,...] at track_index [B,M,N] -> [B,M,N,...]."""
  b = track_index.shape[0]
  return arr[xp.arange(b)[:, None, None], track_index]


def _chosen_mode(xp, score, max_predictions):
  """The mode whose boxes the overlap rate checks: arg-max of normalised confidences.

  The op divides by the float32 sum of all K scores (1/K each if the sum is 0), truncates or
  zero-pads the list to max_predictions and takes the first maximum. Matching it: with
  negative scores (log-probs) the sum is negative and the *most negative* score wins.
  """
  k = score.shape[-1]
  total = score[..., 0]
  for i in range(1, k):  # sequential float32 sum, as in the op
    total = total + score[..., i]
  total = total[..., None]
  nominal = np.float32(1.0) / np.float32(k)
  safe = xp.where(total == 0, np.float32(1), total)
  norm = xp.where(total == 0, nominal, score / safe).astype(xp.float32)
  if k >= max_predictions:
    norm = norm[..., :max_predictions]
  else:
    pad = xp.zeros(norm.shape[:-1] + (max_predictions - k,), xp.float32)
    norm = xp.concatenate([norm, pad], axis=-1)
  return xp.argmax(norm, axis=-1)  # first maximum


def _overlap_steps(xp, inputs: MotionInputs, chosen, gt_f, config, dtype):
  """[B,M,S] bool: the chosen mode's box of some masked agent overlaps another object.

  Predicted box: centre = predicted point, heading from the predicted points, length and
  width from the agent's own GT at the same step (even an invalid, -1 filled one). Other
  objects: every agent valid at the current step and at that step whose object id differs.
  """
  pred = inputs.prediction_trajectory
  cur = config.current_track_step
  steps = config.prediction_to_track_steps()
  sel = xp.take_along_axis(pred, chosen[:, :, None, None, None, None], axis=2)[:, :, 0]
  centre = sel.astype(dtype)  # [B,M,N,S,2]
  box = (centre, geo.prediction_headings(xp, centre), gt_f[..., 2].astype(dtype),
         gt_f[..., 3].astype(dtype))
  gt_o = xp.swapaxes(inputs.ground_truth_trajectory[:, :, steps, :], 1, 2)  # [B,S,A,7]
  valid_o = xp.swapaxes(inputs.ground_truth_is_valid[:, :, steps]
                        & inputs.ground_truth_is_valid[:, :, cur:cur + 1], 1, 2)  # [B,S,A]
  own_id = _gather_agents(xp, inputs.object_id, inputs.track_index)  # [B,M,N]
  if xp is np:
    return _overlap_steps_sparse(box, gt_o, valid_o, own_id, inputs, dtype)
  o = gt_o[:, None, None].astype(dtype)  # [B,1,1,S,A,7]
  # [B,M,N,S,A]: candidate object, valid at current and at the step, not the agent itself.
  other_ok = (valid_o[:, None, None]
              & (inputs.object_id[:, None, None, None, :] != own_id[..., None, None])
              & inputs.slot_mask[..., None, None])
  c1, h1, l1, w1 = box
  hit = geo.boxes_overlap(xp, c1[..., None, :], h1[..., None], l1[..., None], w1[..., None],
                          o[..., :2], o[..., 4], o[..., 2], o[..., 3]) & other_ok
  return xp.any(hit, axis=(2, 4))  # [B,M,S]


def _overlap_steps_sparse(box, gt_o, valid_o, own_id, inputs, dtype):
  """numpy: the exact test only on pairs whose bounding circles meet (most pairs do not)."""
  c1, h1, l1, w1 = box
  b, m, n, s = h1.shape
  # Conservative float32 circle pre-filter (slack far above float32 rounding).
  r1 = geo.bounding_radius(np, np.abs(l1), np.abs(w1)).astype(np.float32)  # [B,M,N,S]
  r2 = geo.bounding_radius(np, np.abs(gt_o[..., 2]), np.abs(gt_o[..., 3]))  # [B,S,A]
  x1, y1 = c1[..., 0].astype(np.float32), c1[..., 1].astype(np.float32)
  dx = x1[..., None] - gt_o[:, None, None, :, :, 0]
  dy = y1[..., None] - gt_o[:, None, None, :, :, 1]
  reach = r1[..., None] + r2[:, None, None] + np.float32(1e-3)
  near = (dx * dx + dy * dy) <= reach * reach * np.float32(1.001)  # [B,M,N,S,A]
  bi, mi, ni, si, ai = np.nonzero(near)
  ok = (valid_o[bi, si, ai] & inputs.slot_mask[bi, mi, ni]
        & (inputs.object_id[bi, ai] != own_id[bi, mi, ni]))
  bi, mi, ni, si, ai = bi[ok], mi[ok], ni[ok], si[ok], ai[ok]
  other = gt_o[bi, si, ai].astype(dtype)
  hit = geo.boxes_overlap(np, c1[bi, mi, ni, si], h1[bi, mi, ni, si], l1[bi, mi, ni, si],
                          w1[bi, mi, ni, si], other[:, :2], other[:, 4], other[:, 2],
                          other[:, 3])
  out = np.zeros((b, m, s), bool)
  out[bi[hit], mi[hit], si[hit]] = True
  return out


def _first_hits(xp, hit, score, valid):
  """[...,R] bool: the hit that the op's score-descending scan meets first.

  The op sorts modes with std::sort (unstable) by raw score; among tied hits any one is
  first, and all tied samples carry the same score, so picking the lowest index gives the
  same pooled samples.
  """
  r = score.shape[-1]
  sj, sk = score[..., None, :], score[..., :, None]  # [..., k, j]
  idx = np.arange(r)
  before = (sj > sk) | ((sj == sk) & (idx[None, :] < idx[:, None]))
  earlier_hit = xp.any(before & hit[..., None, :] & valid[..., None, :], axis=-1)
  return hit & valid & ~earlier_hit


def group_records(inputs: MotionInputs, config: cfg.MotionMetricsConfig | None = None,
                  xp=np) -> GroupRecords:
  """Per-group metric samples of one prepared batch (see module docstring)."""
  config = config or cfg.challenge_config()
  dtype = _hi_dtype(xp)
  cur = config.current_track_step
  steps = config.prediction_to_track_steps()
  r = config.max_predictions
  pred_all = inputs.prediction_trajectory
  k = pred_all.shape[2]
  kk = min(k, r)
  pred = pred_all[:, :, :kk].astype(dtype)  # [B,M,K',N,S,2]
  mask = inputs.slot_mask  # [B,M,N]
  valid_group = xp.any(mask, axis=-1)

  gt_agent = _gather_agents(xp, inputs.ground_truth_trajectory, inputs.track_index)
  valid_agent = _gather_agents(xp, inputs.ground_truth_is_valid, inputs.track_index)
  gt_f = gt_agent[..., steps, :]  # [B,M,N,S,7]
  valid_f = valid_agent[..., steps] & mask[..., None]  # [B,M,N,S]
  gt_xy = gt_f[..., :2].astype(dtype)[:, :, None]  # [B,M,1,N,S,2]
  err = pred - gt_xy
  dist = xp.hypot(err[..., 0], err[..., 1])  # [B,M,K',N,S]

  meas = [s.measurement_step for s in config.step_configurations]
  count = xp.cumsum(valid_f.astype(dtype), axis=-1)[..., meas]  # [B,M,N,C]
  total = xp.cumsum(xp.where(valid_f[:, :, None], dist, 0.0), axis=-1)[..., meas]
  n_slots = xp.sum(mask, axis=-1).astype(dtype)[:, :, None, None]  # [B,M,1,1]
  m4 = mask[:, :, None, :, None]  # [B,M,1,N,1]

  def joint_min(agent_value, agent_ok):
    """Mean over a mode's agents (all must have a value), then min over modes."""
    ok = xp.all(agent_ok | ~mask[..., None], axis=2) & valid_group[..., None]  # [B,M,C]
    joint = xp.sum(xp.where(m4, agent_value, 0.0), axis=3) / xp.maximum(n_slots, 1)
    return xp.where(ok, xp.min(joint, axis=2), 0.0), ok

  ade_agent = total / xp.maximum(count, 1)[:, :, None]  # [B,M,K',N,C]
  min_ade, min_ade_ok = joint_min(ade_agent, count > 0)
  fde_ok = valid_f[..., meas]  # [B,M,N,C]
  min_fde, min_fde_ok = joint_min(dist[..., meas], fde_ok)

  # Miss: displacement at the step in the frame of the GT heading at that step.
  heading = gt_f[..., meas, 4].astype(dtype)  # [B,M,N,C]
  c, s = xp.cos(-heading), xp.sin(-heading)
  ex, ey = err[..., meas, 0], err[..., meas, 1]  # [B,M,K',N,C]
  lon = ex * c[:, :, None] - ey * s[:, :, None]
  lat = ex * s[:, :, None] + ey * c[:, :, None]
  scale = geo.speed_scale(xp, gt_agent[..., cur, 5:7], config, dtype)[:, :, None, :, None]
  lat_thr = np.array([float(np.float32(x.lateral_miss_threshold))
                      for x in config.step_configurations])
  lon_thr = np.array([float(np.float32(x.longitudinal_miss_threshold))
                      for x in config.step_configurations])
  within = (xp.abs(lat / scale) <= lat_thr) & (xp.abs(lon / scale) <= lon_thr)
  mode_hit = xp.all(within | ~m4, axis=3)  # [B,M,K',C]
  has_result = xp.all(fde_ok | ~mask[..., None], axis=2) & valid_group[..., None]  # [B,M,C]
  miss = ~xp.any(mode_hit, axis=2)

  # Overlap of the highest-confidence mode's boxes, any step up to each measurement step.
  # A padded zero can only win if every normalised score is negative, which their unit sum
  # rules out; the clip keeps the gather in range regardless.
  chosen = xp.minimum(_chosen_mode(xp, inputs.prediction_score, r), k - 1)
  per_step = _overlap_steps(xp, inputs, chosen, gt_f, config, dtype)  # [B,M,S]
  overlap = xp.cumsum(per_step.astype(xp.int32), axis=-1)[..., meas] > 0

  # Group types.
  agent_type = _gather_agents(xp, inputs.object_type, inputs.track_index)
  prio = xp.asarray(cfg.OBJECT_TYPE_PRIORITY)[agent_type]
  best = xp.argmax(xp.where(mask, prio, -1), axis=-1)
  object_type = xp.take_along_axis(agent_type, best[..., None], axis=-1)[..., 0]
  traj = geo.classify_trajectories(xp, gt_agent, valid_agent, config, dtype)  # [B,M,N]
  traj_ok = mask & (traj >= 0)
  tprio = xp.where(traj_ok, xp.asarray(cfg.TRAJECTORY_TYPE_PRIORITY)[xp.maximum(traj, 0)], -1)
  tbest = xp.take_along_axis(traj, xp.argmax(tprio, axis=-1)[..., None], axis=-1)[..., 0]
  tbest = xp.where(tbest == cfg.RIGHT_U_TURN, cfg.RIGHT_TURN, tbest)
  trajectory_type = xp.where(xp.any(traj_ok, axis=-1), tbest, -1).astype(xp.int32)

  # mAP samples of the first R modes (padded to R).
  score = inputs.prediction_score[..., :kk].astype(xp.float32)
  hit = xp.swapaxes(mode_hit, 2, 3)  # [B,M,C,K']
  mode_valid = xp.ones(score.shape, bool)
  if kk < r:
    pad = r - kk
    score = xp.concatenate([score, xp.zeros(score.shape[:-1] + (pad,), xp.float32)], -1)
    mode_valid = xp.concatenate([mode_valid, xp.zeros(score.shape[:-1] + (pad,), bool)], -1)
    hit = xp.concatenate([hit, xp.zeros(hit.shape[:-1] + (pad,), bool)], -1)
  first = _first_hits(xp, hit, score[:, :, None], mode_valid[:, :, None])
  soft_keep = mode_valid[:, :, None] & (~hit | first)

  return GroupRecords(
      valid=valid_group, object_type=xp.where(valid_group, object_type, 0).astype(xp.int32),
      trajectory_type=xp.where(valid_group, trajectory_type, -1),
      min_ade=min_ade, min_ade_valid=min_ade_ok, min_fde=min_fde, min_fde_valid=min_fde_ok,
      miss=miss & has_result, has_result=has_result, overlap=overlap & valid_group[..., None],
      mode_score=score, mode_valid=mode_valid, mode_tp=first, mode_soft_keep=soft_keep)
