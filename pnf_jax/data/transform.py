"""Parsed WOMD records -> agent-centric feature arrays, as TF ops on whole batches.

Every function here takes the dict of a batched `tf.io.parse_example` (leading axis B) and is
vectorised over scenarios, targets, agents and roadgraph samples: no Python loop runs per
example. The output keys are the `Batch` field names (pnf_jax/data/batch.py).
"""

from __future__ import annotations

import functools
import math

import tensorflow as tf

from pnf_jax.data import batch as batch_lib
from pnf_jax.data import frames
from pnf_jax.data import womd_spec

_FAR = 1e9  # distance given to absent agents/segments so top-k never prefers them


def _stack_last(values: list[tf.Tensor]) -> tf.Tensor:
  """tf.stack(values, axis=-1), as a stack on a new first axis moved last: TF's stack along
  the innermost axis copies value by value, several times slower for the roadgraph's [B,T,P,L]
  planes; the values are the same."""
  rank = len(values[0].shape)
  return tf.transpose(tf.stack(values, axis=0), list(range(1, rank + 1)) + [0])


def _track(trajectory: tf.Tensor, first: str, last: str | None = None) -> tf.Tensor:
  """trajectory[..., first:last] (inclusive) of [..., 7] TRACK_FEATURES columns, by name."""
  return batch_lib.columns(trajectory, batch_lib.TRACK_FEATURES, first, last or first)


def _rotate(xy: tf.Tensor, cos: tf.Tensor, sin: tf.Tensor) -> tf.Tensor:
  """Rotates [..., 2] vectors by the angle whose cos/sin broadcast against xy[..., 0]."""
  return _stack_last(list(frames.rotate(xy[..., 0], xy[..., 1], cos, sin)))


def _to_frame(xy: tf.Tensor, origin: tf.Tensor, cos: tf.Tensor, sin: tf.Tensor) -> tf.Tensor:
  """Global points -> a frame with `origin` and heading (cos, sin); broadcasting shapes."""
  return _rotate(xy - origin, cos, -sin)


def _wrap_angle(a: tf.Tensor) -> tf.Tensor:
  return tf.math.floormod(a + math.pi, 2.0 * math.pi) - math.pi


def _finite_or(x: tf.Tensor, fill: float) -> tf.Tensor:
  return tf.where(tf.math.is_finite(x), x, tf.cast(fill, x.dtype))


_STATE_FIELDS = ("x", "y", "length", "width", "bbox_yaw", "velocity_x", "velocity_y")


class AgentStates:
  """The states of all agents as WOMD parses them: field by field, per time span (WOMD's past
  10, current 1, future 80 steps, or another `womd_spec.Timing`'s; steps are numbered 0..G-1
  across the spans).

  `valid(start, stop)` [B,128,W]: claimed valid and every field finite, over steps
  [start, stop); `any_valid` [B,128]: valid at some step; `nonfinite` [B]: states that claimed
  to be valid but held NaN/inf in a coordinate, heading, velocity or size.
  `trajectory(start, stop, select)` stacks what `select` picks (a gather) of each field over
  those steps to [..., 7]. Only the steps and agents picked are concatenated and stacked, not
  all 128 x 91 states, and those only where they are an output (evaluation's tracks): stacking
  every state is a large share of a training transform's work.
  """

  def __init__(self, parsed: dict[str, tf.Tensor],
               timing: womd_spec.Timing = womd_spec.WOMD_TIMING):
    self._num_steps = timing.num_steps
    self._spans = []  # (first step, end step, {field: [B,128,S]} with "finite" and "valid")
    first, nonfinite, any_valid = 0, [], []
    for span, length in timing.spans.items():
      fields = {f: parsed[f"state/{span}/{f}"] for f in _STATE_FIELDS}
      finite = functools.reduce(tf.logical_and, [tf.math.is_finite(v) for v in fields.values()])
      claimed = parsed[f"state/{span}/valid"] > 0
      fields["finite"], fields["valid"] = finite, claimed & finite
      self._spans.append((first, first + length, fields))
      nonfinite.append(tf.reduce_sum(tf.cast(claimed & ~finite, tf.int32), axis=[1, 2]))
      any_valid.append(tf.reduce_any(fields["valid"], axis=-1))
      first += length
    self.nonfinite = tf.add_n(nonfinite)
    self.any_valid = functools.reduce(tf.logical_or, any_valid)

  def _steps(self, key: str, start: int, stop: int) -> tf.Tensor:
    """[B,128,stop-start] of one field over steps [start, stop), from the spans they cross."""
    pieces = [f[key][:, :, max(start, a) - a:min(stop, b) - a]
              for a, b, f in self._spans if a < stop and start < b]
    return pieces[0] if len(pieces) == 1 else tf.concat(pieces, axis=-1)

  def valid(self, start: int = 0, stop: int | None = None) -> tf.Tensor:
    return self._steps("valid", start, self._num_steps if stop is None else stop)

  def trajectory(self, start: int = 0, stop: int | None = None,
                 select=lambda x: x) -> tf.Tensor:
    """[..., 7] (x, y, length, width, heading, velocity x, y) of the picked states; a
    non-finite state's values become WOMD's -1 fill, so that no NaN reaches any arithmetic."""
    stop = self._num_steps if stop is None else stop
    finite = select(self._steps("finite", start, stop))
    return _stack_last([tf.where(finite, select(self._steps(f, start, stop)), -1.0)
                        for f in _STATE_FIELDS])


def select_targets(parsed: dict[str, tf.Tensor], current_valid: tf.Tensor,
                   num_targets: int) -> tuple[tf.Tensor, tf.Tensor]:
  """The first `num_targets` tracks_to_predict valid at the current step, in slot order.

  Returns target_slot [B,T] int32 (-1 padding) and target_valid [B,T] bool.
  """
  n = womd_spec.NUM_AGENTS
  wanted = (parsed["state/tracks_to_predict"] > 0) & current_valid  # [B,128]
  # Higher score for lower slot index among wanted agents: top-k keeps slot order.
  score = tf.where(wanted, tf.cast(n - tf.range(n), tf.int32)[None, :], 0)
  top, slot = tf.math.top_k(score, k=num_targets, sorted=True)
  valid = top > 0
  return tf.where(valid, slot, -1), valid


def _gather_slots(values: tf.Tensor, slots: tf.Tensor) -> tf.Tensor:
  """values [B,128,...] gathered at slots [B,...] (with -1 read as slot 0, masked later)."""
  return tf.gather(values, tf.maximum(slots, 0), batch_dims=1)


def transform(parsed: dict[str, tf.Tensor], layout: batch_lib.BatchLayout
              ) -> tuple[dict[str, tf.Tensor], dict[str, tf.Tensor]]:
  """(every flat Batch field but the MLLM multi-hots, counters) from a batched parse.

  Counters (`batch.COUNTERS`): `nonfinite_states` [B], the states claimed valid that held
  NaN/inf.
  """
  t, a = layout.num_targets, layout.num_agents
  timing = layout.timing
  cur = timing.current_index
  hist = layout.num_history
  if hist > timing.num_history or layout.num_future > timing.num_future:
    raise ValueError(f"num_history {hist} / num_future {layout.num_future}: the records hold "
                     f"{timing.num_history} / {timing.num_future} steps")
  states = AgentStates(parsed, timing)
  target_slot, target_valid = select_targets(parsed, states.valid(cur, cur + 1)[..., 0], t)
  agent_type = tf.cast(_finite_or(parsed["state/type"], 0.0), tf.int32)
  agent_type = tf.where((agent_type >= 0) & (agent_type < womd_spec.NUM_AGENT_TYPES), agent_type, 4)

  # Target frames at the current step.
  target_state = states.trajectory(cur, cur + 1,
                                   lambda x: _gather_slots(x[:, :, 0], target_slot))  # [B,T,7]
  origin = _track(target_state, "x", "y")
  heading = tf.where(target_valid, _track(target_state, "heading")[..., 0], 0.0)
  origin = tf.where(target_valid[..., None], origin, 0.0)
  cos, sin = tf.cos(heading), tf.sin(heading)

  # Context agents: the nearest (at their last valid history position) to each target.
  hist_valid = states.valid(cur - hist + 1, cur + 1)  # [B,128,H]
  hist_traj = states.trajectory(cur - hist + 1, cur + 1)  # [B,128,H,7]
  last = tf.argmax(tf.cast(hist_valid, tf.int32) * tf.range(1, hist + 1)[None, None], axis=-1,
                   output_type=tf.int32)  # index of the last valid history step
  ref_xy = tf.gather(_track(hist_traj, "x", "y"), last, batch_dims=2)  # [B,128,2]
  any_hist = tf.reduce_any(hist_valid, axis=-1)  # [B,128]
  dist = tf.norm(ref_xy[:, None] - origin[:, :, None], axis=-1)  # [B,T,128]
  is_self = tf.equal(tf.range(womd_spec.NUM_AGENTS)[None, None], target_slot[..., None])
  usable = any_hist[:, None] & ~is_self & target_valid[..., None]
  dist = tf.where(usable, dist, _FAR)
  neg, ctx = tf.math.top_k(-dist, k=a - 1, sorted=True)
  ctx = tf.where(neg > -_FAR, ctx, -1)
  agent_slot = tf.concat([target_slot[..., None], ctx], axis=-1)  # [B,T,A]

  g_traj = _gather_slots(hist_traj, agent_slot)  # [B,T,A,H,7]
  g_valid = _gather_slots(hist_valid, agent_slot) & (agent_slot >= 0)[..., None]
  g_type = _gather_slots(agent_type, agent_slot)  # [B,T,A]
  c4, s4 = cos[:, :, None, None], sin[:, :, None, None]
  xy = _to_frame(_track(g_traj, "x", "y"), origin[:, :, None, None], c4, s4)
  rel_heading = _track(g_traj, "heading")[..., 0] - heading[:, :, None, None]
  vel = _rotate(_track(g_traj, "velocity_x", "velocity_y"), c4, -s4)
  agent_features = tf.concat([xy, tf.cos(rel_heading)[..., None], tf.sin(rel_heading)[..., None],
                              vel, _track(g_traj, "length", "width")], axis=-1)
  agent_features = tf.where(g_valid[..., None], agent_features, 0.0)

  # The target's future in its frame.
  future = (cur + 1, cur + 1 + layout.num_future)
  fut = states.trajectory(*future, lambda x: _gather_slots(x, target_slot))  # [B,T,F,7]
  fut_valid = _gather_slots(states.valid(*future), target_slot)
  fut_valid &= target_valid[..., None]
  c3, s3 = cos[:, :, None], sin[:, :, None]
  fut_xy = _to_frame(_track(fut, "x", "y"), origin[:, :, None], c3, s3)
  fut_heading = _wrap_angle(_track(fut, "heading")[..., 0] - heading[..., None])
  fut_vel = _rotate(_track(fut, "velocity_x", "velocity_y"), c3, -s3)
  mask3 = fut_valid[..., None]

  out = {
      "agents/features": agent_features,
      # Categories are int8 ids, -1 for none (batch.py says why).
      "agents/type": tf.cast(tf.where(agent_slot >= 0, g_type, -1), tf.int8),
      "agents/valid": g_valid,
      "agents/slot": agent_slot,
      "targets/future_xy": tf.where(mask3, fut_xy, 0.0),
      "targets/future_heading": tf.where(fut_valid, fut_heading, 0.0),
      "targets/future_velocity": tf.where(mask3, fut_vel, 0.0),
      "targets/future_valid": fut_valid,
      "targets/valid": target_valid,
      "targets/slot": target_slot,
      "targets/type": tf.where(target_valid, _gather_slots(agent_type, target_slot), 0),
      "targets/frame_origin": origin,
      "targets/frame_heading": heading,
      "tracks/trajectory": states.trajectory(),  # [B,128,G,7]; evaluation only
      "tracks/valid": states.valid(),
      "tracks/object_id": tf.where(agent_type > 0, tf.cast(_finite_or(parsed["state/id"], -1.0),
                                                     tf.int32), -1),
      "tracks/object_type": tf.where(states.any_valid, agent_type, 0),
      "scenario_id": tf.io.decode_raw(parsed["scenario/id"], tf.uint8,
                                      fixed_length=batch_lib.SCENARIO_ID_BYTES),
      "scenario_valid": tf.reduce_any(target_valid, axis=-1),
  }
  out.update(roadgraph_features(parsed, origin, cos, sin, target_valid, layout))
  out.update(traffic_light_features(parsed, origin, cos, sin, layout))
  return out, {"nonfinite_states": states.nonfinite}


def roadgraph_features(parsed: dict[str, tf.Tensor], origin: tf.Tensor, cos: tf.Tensor,
                       sin: tf.Tensor, target_valid: tf.Tensor,
                       layout: batch_lib.BatchLayout) -> dict[str, tf.Tensor]:
  """The P nearest polyline segments (<= L points each) per target, in the target frame.

  Samples are grouped into polylines by `roadgraph_samples/id` (consecutive samples with the
  same id), and each polyline is cut into segments of at most L points. Segment distance is
  from the target to the segment's centroid.
  """
  p, l = layout.num_polylines, layout.points_per_polyline
  # WOMD pads a scene's roadgraph at the end, and small maps use a fraction of the samples
  # (the synthetic demo's 1-15k of 20k): every row is cut after the batch's last valid
  # sample, so the work below runs over used samples only. The output is the same (what lies
  # after the cut is invalid in every row).
  claimed = parsed["roadgraph_samples/valid"][..., 0] > 0
  width = tf.shape(claimed)[1]
  n = tf.maximum(tf.reduce_max(tf.where(claimed, tf.range(1, width + 1)[None], 0)), 1)
  xyz = parsed["roadgraph_samples/xyz"][:, :n]
  b = tf.shape(xyz)[0]
  xy = xyz[..., 0:2]
  direction = parsed["roadgraph_samples/dir"][:, :n, 0:2]
  rg_type = tf.cast(parsed["roadgraph_samples/type"][:, :n, 0], tf.int32)
  rg_id = parsed["roadgraph_samples/id"][:, :n, 0]
  finite = tf.reduce_all(tf.math.is_finite(xy), -1) & tf.reduce_all(tf.math.is_finite(direction), -1)
  valid = claimed[:, :n] & finite
  # Non-finite samples are invalid; the sums and the gathered points below take their values
  # through tf.math.multiply_no_nan with a zero weight (0 for NaN and inf), not a pass of
  # tf.where over every sample.
  rg_type = tf.where((rg_type >= 0) & (rg_type < womd_spec.NUM_ROADGRAPH_TYPES), rg_type, 0)

  idx = tf.broadcast_to(tf.range(n)[None], [b, n])
  prev_valid = tf.pad(valid[:, :-1], [[0, 0], [1, 0]])
  prev_id = tf.pad(rg_id[:, :-1], [[0, 0], [1, 0]], constant_values=-1)
  run_start = valid & (~prev_valid | tf.not_equal(rg_id, prev_id))
  # A sample's id counts the starts up to it, so ids ascend along a row (an invalid sample
  # joins the segment before it with weight 0; id 0 holds what precedes the first start), and
  # row r adds r * span: a row needs as many ids as the batch's largest count (segments per
  # scene, far fewer than n samples), and the flat ids are sorted, which the sorted segment ops
  # take in one pass.
  def flat_ids(starts):
    local = tf.cumsum(tf.cast(starts, tf.int32), axis=1)
    span = tf.reduce_max(local) + 1
    return tf.reshape(local + (tf.range(b) * span)[:, None], [-1]), span

  def per_segment(reduce, values, ids, size, empty):
    """reduce (a sorted tf.math.segment_*) of flat values, padded to `size` segments."""
    out = reduce(values, ids)  # as long as the last id + 1
    return tf.pad(out, [[0, size - tf.shape(out)[0]]] + [[0, 0]] * (len(values.shape) - 1),
                  constant_values=empty)

  flat_idx = tf.reshape(idx, [-1])
  run_id, _ = flat_ids(run_start)
  run_first = tf.math.segment_min(flat_idx, run_id)
  pos_in_run = idx - tf.reshape(tf.gather(run_first, run_id), [b, n])
  seg_start = run_start | (valid & tf.equal(pos_in_run % l, 0))
  seg_id, used = flat_ids(seg_start)
  num_segments = b * used
  ones = tf.reshape(tf.cast(valid, tf.float32), [-1])
  count = per_segment(tf.math.segment_sum, ones, seg_id, num_segments, 0.0)
  centroid = per_segment(tf.math.segment_sum,
                         tf.math.multiply_no_nan(tf.reshape(xy, [-1, 2]), ones[:, None]), seg_id,
                         num_segments, 0.0)
  centroid = tf.reshape(centroid / tf.maximum(count, 1.0)[:, None], [b, used, 2])
  count = tf.reshape(count, [b, used])
  # A sample index within its own row (the int32 maximum for an empty segment).
  first = tf.reshape(per_segment(tf.math.segment_min, flat_idx, seg_id, num_segments,
                                 tf.int32.max), [b, used])

  seg_dist = tf.norm(centroid[:, None] - origin[:, :, None], axis=-1)  # [B,T,used]
  real = (count > 0) & tf.not_equal(tf.range(used), 0)[None]
  seg_dist = tf.where(real[:, None] & target_valid[..., None], seg_dist, _FAR)
  k = tf.minimum(p, used)
  neg, sel = tf.math.top_k(-seg_dist, k=k, sorted=True)  # [B,T,k]
  pad = p - k
  neg = tf.pad(neg, [[0, 0], [0, 0], [0, pad]], constant_values=-_FAR)
  sel = tf.pad(sel, [[0, 0], [0, 0], [0, pad]])
  seg_ok = neg > -_FAR
  sel_first = tf.gather(first, sel, batch_dims=1)  # [B,T,P]
  sel_count = tf.gather(count, sel, batch_dims=1)
  point = tf.range(l)[None, None, None]
  point_valid = seg_ok[..., None] & (tf.cast(point, tf.float32) < sel_count[..., None])
  sample = tf.clip_by_value(sel_first[..., None] + point, 0, n - 1)  # [B,T,P,L]
  sample = tf.reshape(sample, [b, -1])
  # One gather of a packed [B,n,5] table (x, y, dir x, dir y, type) instead of three, unstacked
  # once into its five columns.
  packed = tf.concat([xy, direction, tf.cast(rg_type, tf.float32)[..., None]], axis=-1)
  gx, gy, gdx, gdy, gtype = tf.unstack(
      tf.reshape(tf.gather(packed, sample, batch_dims=1), [b, -1, p, l, 5]), axis=-1)
  c4, s4 = cos[:, :, None, None], sin[:, :, None, None]
  ox, oy = origin[:, :, None, None, 0], origin[:, :, None, None, 1]
  mask = tf.cast(point_valid, tf.float32)
  # The target frame (`_to_frame` on the planes the gather gave): invalid points become 0
  # through multiply_no_nan, not a masking pass over the result.
  planes = frames.rotate(gx - ox, gy - oy, c4, -s4) + frames.rotate(gdx, gdy, c4, -s4)
  features = _stack_last([tf.math.multiply_no_nan(v, mask) for v in planes])
  g_type = tf.cast(tf.where(point_valid, tf.cast(gtype, tf.int32), -1), tf.int8)
  return {"roadgraph/features": features, "roadgraph/type": g_type,
          "roadgraph/valid": point_valid}


def traffic_light_features(parsed: dict[str, tf.Tensor], origin: tf.Tensor, cos: tf.Tensor,
                           sin: tf.Tensor, layout: batch_lib.BatchLayout) -> dict[str, tf.Tensor]:
  """Traffic-light states over the H history steps with positions, per target frame."""
  hist = layout.num_history

  def history(key):
    full = tf.concat([parsed[f"traffic_light_state/past/{key}"],
                      parsed[f"traffic_light_state/current/{key}"]], axis=1)  # [B,H_rec,S]
    return full[:, layout.timing.num_history - hist:]

  xy = _stack_last([history("x"), history("y")])  # [B,H,S,2]
  state = tf.cast(history("state"), tf.int32)
  finite = tf.reduce_all(tf.math.is_finite(xy), axis=-1)
  valid = (history("valid") > 0) & finite
  xy = tf.where(finite[..., None], xy, 0.0)
  state = tf.where((state >= 0) & (state < womd_spec.NUM_TRAFFIC_LIGHT_STATES), state, 0)
  c4, s4 = cos[:, :, None, None], sin[:, :, None, None]
  local = _to_frame(xy[:, None], origin[:, :, None, None], c4, s4)  # [B,T,H,S,2]
  shape = tf.shape(local)[:-1]
  valid = tf.broadcast_to(valid[:, None], shape)
  state = tf.broadcast_to(state[:, None], shape)
  return {"traffic_lights/features": tf.where(valid[..., None], local, 0.0),
          "traffic_lights/state": tf.cast(tf.where(valid, state, -1), tf.int8),
          "traffic_lights/valid": valid}
