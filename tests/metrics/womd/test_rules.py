"""Hand-computable cases for each rule of shared/notes/METRICS.md part A (WOMD op)."""

import numpy as np
import pytest

from pnf_jax.metrics.womd import config as cfg
from pnf_jax.metrics.womd import geometry as geo
from tests.metrics.womd.scenes import future_2hz, metrics, scene, stack_scenes, track

V5, V9, V15 = "TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15"
F32_UP = lambda x: float(np.nextafter(np.float32(x), np.float32(np.inf)))


def exact_pred(gt, k=1):
  return np.repeat(future_2hz(gt)[None, None, None], k, axis=1)  # [1,K,1,16,2]


# ---- A1/A2: timeline, minADE / minFDE --------------------------------------------------

def test_prediction_step_i_is_compared_with_gt_index_15_plus_5i():
  gt = track(speed=10.0)
  pred = exact_pred(gt)
  pred[0, 0, 0, 5, 1] += 1.0  # 1 m off at step 5 = 3 s = GT index 40
  r = metrics(scene([gt], pred))
  assert r[V5]["minFDE"] == pytest.approx(1.0)
  assert r[V5]["minADE"] == pytest.approx(1.0 / 6)  # steps 0..5
  assert r[V9]["minADE"] == pytest.approx(1.0 / 10)
  assert r[V9]["minFDE"] == 0.0
  assert r[V15]["minADE"] == pytest.approx(1.0 / 16)


def test_ade_averages_valid_steps_only_and_invalid_final_step_drops_fde_sample():
  gt = track()
  valid = np.ones((1, 91), bool)
  valid[0, 40] = False  # the 3 s measurement step
  pred = exact_pred(gt)
  pred[0, 0, 0, :, 1] += 2.0  # 2 m everywhere
  pred[0, 0, 0, 4, 1] += 4.0  # 6 m at 2.5 s
  r = metrics(scene([gt], pred, valid=valid))
  assert r[V5]["minADE"] == pytest.approx((2.0 * 4 + 6.0) / 5)  # 5 valid of steps 0..5
  assert r[V5]["minFDE"] == 0.0  # no sample: 0.0, not -1
  assert r[V5]["MissRate"] == 0.0  # no mode has a result either
  assert r[V9]["minFDE"] == pytest.approx(2.0)


def test_only_first_six_modes_in_input_order_count():
  gt = track()
  pred = exact_pred(gt, k=8) + 10.0
  pred[0, 7] = future_2hz(gt)  # perfect, but mode 7
  scores = np.array([[0.01] * 7 + [0.9]])
  r = metrics(scene([gt], pred, scores=scores))
  assert r[V15]["minADE"] == pytest.approx(10 * np.sqrt(2), rel=1e-6)
  assert r[V15]["MissRate"] == 1.0


def test_joint_mode_value_is_mean_of_agents_and_needs_all_agents():
  a, b = track(y0=0.0), track(y0=10.0)
  pred = np.stack([future_2hz(a), future_2hz(b)])[None, None].repeat(2, axis=1)  # [1,2,2,16,2]
  pred[0, 0, 0, :, 0] += 1.0  # mode 0: agent a 1 m off -> joint 0.5
  pred[0, 1, 1, :, 0] += 3.0  # mode 1: agent b 3 m off -> joint 1.5
  r = metrics(scene([a, b], pred, groups=[[0, 1]]))
  assert r[V15]["minADE"] == pytest.approx(0.5)
  valid = np.ones((2, 91), bool)
  valid[1, 90] = False  # agent b has no 8 s GT: no mode has an 8 s FDE
  r = metrics(scene([a, b], pred, groups=[[0, 1]], valid=valid))
  assert r[V15]["minFDE"] == 0.0 and r[V9]["minFDE"] == pytest.approx(0.5)


def test_group_type_is_highest_priority_type_and_absent_types_are_minus_one():
  a, b = track(y0=0.0), track(y0=10.0)
  pred = np.stack([future_2hz(a), future_2hz(b)])[None, None]
  r = metrics(scene([a, b], pred, groups=[[0, 1]], types=[1, 2]))
  assert r["TYPE_PEDESTRIAN_5"]["minADE"] == 0.0
  assert all(v == -1.0 for v in r[V5].values())
  assert all(v == -1.0 for v in r["TYPE_CYCLIST_15"].values())


def test_pooling_is_over_groups_not_a_mean_of_scenario_means():
  g = track()
  p1 = exact_pred(g) + np.array([3.0, 0.0])
  one = scene([g], p1)  # one group, ADE 3
  p2 = np.concatenate([exact_pred(g), exact_pred(g)])  # two groups, ADE 0
  two = scene([g, track(y0=20)], p2, groups=[[0], [0]])
  one = {k: (np.concatenate([v, np.zeros((1, 1) + v.shape[2:], v.dtype)], axis=1)
             if k.startswith("prediction") else v) for k, v in one.items()}
  one["prediction_ground_truth_indices_mask"][0, 1] = False  # padding group, skipped
  gt_pad = {k: (np.concatenate([v, v], axis=1) if k in ("ground_truth_trajectory",
                                                       "ground_truth_is_valid", "object_type")
                else v) for k, v in one.items()}
  r = metrics(stack_scenes(gt_pad, two))
  assert r[V15]["minADE"] == pytest.approx(1.0)  # (3 + 0 + 0) / 3, not (3 + 0) / 2


# ---- A3: miss rate -----------------------------------------------------------------------

@pytest.mark.parametrize("axis,threshold", [(1, 1.0), (0, 2.0)])
def test_miss_threshold_exactly_on_boundary_is_hit_next_float_is_miss(axis, threshold):
  gt = track(speed=12.0)  # above 11 m/s: scale 1
  for offset, expect in ((threshold, 0.0), (None, 1.0)):
    pred = exact_pred(gt)
    target = np.float32(gt[40, axis])
    pred[0, 0, 0, 5, axis] = (target + np.float32(threshold) if offset is not None
                              else np.nextafter(target + np.float32(threshold), np.float32(np.inf)))
    r = metrics(scene([gt], pred))
    assert r[V5]["MissRate"] == expect


def test_miss_frame_is_gt_heading_at_measurement_step():
  gt = track(speed=12.0)
  gt[40, 4] = np.pi / 2  # heading at the 3 s step only
  pred = exact_pred(gt)
  pred[0, 0, 0, 5, 0] += 1.5  # along current heading, but lateral at the 3 s heading
  assert metrics(scene([gt], pred))[V5]["MissRate"] == 1.0
  pred = exact_pred(gt)
  pred[0, 0, 0, 5, 1] += 1.5  # longitudinal at the 3 s heading
  assert metrics(scene([gt], pred))[V5]["MissRate"] == 0.0


@pytest.mark.parametrize("speed,scale", [(0.0, 0.5), (1.0, 0.5), (6.2, 0.75), (20.0, 1.0)])
def test_speed_scale_from_current_speed(speed, scale):
  got = geo.speed_scale(np, np.array([speed, 0.0]), cfg.challenge_config(), np.float64)
  assert got == pytest.approx(scale, rel=1e-6)
  gt = track(speed=speed)
  for lateral, expect in ((scale * 0.99, 0.0), (scale * 1.01, 1.0)):
    pred = exact_pred(gt)
    pred[0, 0, 0, 5, 1] += lateral
    assert metrics(scene([gt], pred))[V5]["MissRate"] == expect


def test_invalid_current_state_still_reads_its_velocity_fill():
  gt = track(speed=20.0)
  gt[10] = -1.0  # the dataset's fill: vx = vy = -1, speed sqrt(2)
  valid = np.ones((1, 91), bool)
  valid[0, 10] = False
  c = 0.5 + 0.5 * (np.sqrt(2) - 1.4) / 9.6
  for lateral, expect in ((c - 1e-4, 0.0), (c + 1e-4, 1.0)):
    pred = exact_pred(gt)
    pred[0, 0, 0, 5, 1] += lateral
    assert metrics(scene([gt], pred, valid=valid))[V5]["MissRate"] == expect


def test_joint_hit_needs_every_agent_within():
  a, b = track(y0=0.0, speed=12), track(y0=10.0, speed=12)
  pred = np.stack([future_2hz(a), future_2hz(b)])[None, None]
  pred[0, 0, 1, 5, 1] += 1.5  # agent b misses at 3 s
  assert metrics(scene([a, b], pred, groups=[[0, 1]]))[V5]["MissRate"] == 1.0


# ---- A4: overlap rate --------------------------------------------------------------------

def test_touching_boxes_do_not_overlap_crossing_ones_do():
  ego = track(y0=0.0)
  for y, expect in ((2.0, 0.0), (1.9, 1.0)):
    other = track(y0=y)  # width 2 side by side: edges touch at y = 1
    r = metrics(scene([ego, other], exact_pred(ego)))
    assert r[V5]["OverlapRate"] == expect


def test_overlap_mode_is_argmax_of_normalised_scores_so_negative_scores_pick_most_negative():
  ego, other = track(y0=0.0), track(y0=30.0)
  pred = exact_pred(ego, k=2)
  pred[0, 1, 0, :, 1] += 30.0  # mode 1 drives through the other agent
  assert metrics(scene([ego, other], pred, scores=[[0.9, 0.1]]))[V5]["OverlapRate"] == 0.0
  assert metrics(scene([ego, other], pred, scores=[[0.1, 0.9]]))[V5]["OverlapRate"] == 1.0
  # Log-probs: the sum is negative, so dividing flips the order: -5 is chosen over -0.1.
  assert metrics(scene([ego, other], pred, scores=[[-0.1, -5.0]]))[V5]["OverlapRate"] == 1.0
  # A zero sum gives every mode 1/K and the first one wins.
  assert metrics(scene([ego, other], pred, scores=[[1.0, -1.0]]))[V5]["OverlapRate"] == 0.0


def test_overlap_skips_objects_invalid_at_current_step_and_counts_non_predicted_ones():
  ego, other = track(y0=0.0), track(y0=1.0)
  valid = np.ones((2, 91), bool)
  valid[1, 10] = False
  assert metrics(scene([ego, other], exact_pred(ego), valid=valid))[V5]["OverlapRate"] == 0.0
  assert metrics(scene([ego, other], exact_pred(ego)))[V5]["OverlapRate"] == 1.0


def test_predicted_box_size_is_own_gt_at_the_future_step_and_heading_from_points():
  ego = track(length=4.0)
  ahead = track(x0=8.0, length=4.0, speed=10.0)  # 4 m gap, nose to tail
  assert metrics(scene([ego, ahead], exact_pred(ego)))[V5]["OverlapRate"] == 0.0
  ego_long = ego.copy()
  ego_long[11:, 2] = 13.0  # own future length reaches 2 m into the agent ahead
  assert metrics(scene([ego_long, ahead], exact_pred(ego_long)))[V5]["OverlapRate"] == 1.0
  # The box heading comes from the predicted points (+y here), not the GT heading (+x).
  side = track(heading=0.0, length=2.0, width=0.5)
  pred = exact_pred(side)
  pred[0, 0, 0, :, 0] = 0.0
  pred[0, 0, 0, :, 1] = -3.0 + 0.5 * np.arange(16)  # moves along +y
  for x, expect in ((0.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 0.0, 0.0))):
    other = track(x0=x, y0=3.0, width=0.5, length=0.5, speed=0.0)
    r = metrics(scene([side, other], pred))
    assert (r[V5]["OverlapRate"], r[V9]["OverlapRate"], r[V15]["OverlapRate"]) == expect


def test_every_group_gives_an_overlap_sample_even_without_future_gt():
  ego = track()
  valid = np.ones((1, 91), bool)
  valid[0, 11:] = False
  r = metrics(scene([ego, track(y0=50)], exact_pred(ego), valid=np.concatenate(
      [valid, np.ones((1, 91), bool)])))
  assert r[V5]["OverlapRate"] == 0.0 and r[V5]["minADE"] == 0.0


# ---- A5: trajectory types ----------------------------------------------------------------

@pytest.mark.parametrize("kwargs,expect", [
    (dict(speed=0.2), cfg.STATIONARY),
    (dict(speed=10.0), cfg.STRAIGHT),
    (dict(speed=10.0, heading=1.0), cfg.STRAIGHT),
    (dict(speed=5.0, yaw_rate=0.2), cfg.LEFT_TURN),
    (dict(speed=5.0, yaw_rate=-0.2), cfg.RIGHT_TURN),
    (dict(speed=3.0, yaw_rate=0.5), cfg.LEFT_U_TURN),
    (dict(speed=3.0, yaw_rate=-0.5), cfg.RIGHT_U_TURN),
])
def test_trajectory_type_rules(kwargs, expect):
  gt = track(**kwargs)
  got = geo.classify_trajectories(np, gt[None], np.ones((1, 91), bool),
                                  cfg.challenge_config(), np.float64)
  assert int(got[0]) == expect


def test_straight_left_right_by_lateral_offset_and_unclassifiable():
  gt = track(speed=10.0)
  c = cfg.challenge_config()
  for dy, expect in ((3.0, cfg.STRAIGHT_LEFT), (-3.0, cfg.STRAIGHT_RIGHT), (2.4, cfg.STRAIGHT)):
    g = gt.copy()
    g[90, 1] = dy  # end 3 m to the side, same heading
    assert int(geo.classify_trajectories(np, g, np.ones(91, bool), c, np.float64)) == expect
  v = np.ones(91, bool)
  v[10] = False
  assert int(geo.classify_trajectories(np, gt, v, c, np.float64)) == -1
  v = np.ones(91, bool)
  v[11:] = False
  assert int(geo.classify_trajectories(np, gt, v, c, np.float64)) == -1


# ---- A6: mAP and soft mAP ----------------------------------------------------------------

def test_duplicate_hits_are_false_positives_in_map_and_dropped_in_soft_map():
  a, b = track(y0=0.0), track(y0=40.0)
  pred = np.concatenate([exact_pred(a, 6), exact_pred(b, 6)])  # every mode a hit
  scores = [[0.9, 0.8, 0.7, 0.6, 0.5, 0.4], [0.65, 0.1, 0.1, 0.1, 0.1, 0.1]]
  r = metrics(scene([a, b], pred, scores=scores))
  # Sorted: .9 TP, .8 FP, .7 FP, .65 TP -> envelope 1 to recall .5, .5 to recall 1.
  assert r[V5]["mAP"] == pytest.approx(0.75)
  assert r[V5]["SoftmAP"] == pytest.approx(1.0)


def test_one_agent_alone_in_its_bucket_gets_ap_one_despite_duplicates():
  a = track()
  r = metrics(scene([a], exact_pred(a, 6), scores=[[0.3, 0.2, 0.2, 0.1, 0.1, 0.1]]))
  assert r[V5]["mAP"] == 1.0 and r[V5]["SoftmAP"] == 1.0
  # With all scores equal the duplicate FPs sort before the TP: precision 1/6 at recall 1.
  r = metrics(scene([a], exact_pred(a, 6)))
  assert r[V5]["mAP"] == pytest.approx(1 / 6) and r[V5]["SoftmAP"] == 1.0


def test_equal_scores_put_false_positives_first():
  a = track()
  pred = exact_pred(a, 2)
  pred[0, 1, 0, :, 1] += 5.0  # mode 1 misses, same score as the hit
  r = metrics(scene([a], pred, scores=[[0.5, 0.5]]))
  assert r[V5]["mAP"] == pytest.approx(0.5)


def test_map_is_mean_over_non_empty_buckets_only():
  straight, turn = track(y0=0.0), track(y0=40.0, speed=5.0, yaw_rate=0.4)
  pred = np.concatenate([exact_pred(straight), exact_pred(turn) + 20.0])
  r = metrics(scene([straight, turn], pred))
  assert r[V5]["mAP"] == pytest.approx(0.5)  # (1 + 0) / 2, not / 7


def test_group_without_result_adds_no_map_sample():
  a, b = track(y0=0.0), track(y0=40.0)
  valid = np.ones((2, 91), bool)
  valid[1, 40] = False
  pred = np.concatenate([exact_pred(a), exact_pred(b) + 20.0])
  r = metrics(scene([a, b], pred, valid=valid))
  assert r[V5]["mAP"] == 1.0  # b neither a sample nor in the ground-truth count


# ---- A1 scenario rules and A7 leaderboard -------------------------------------------------

def test_rows_sharing_a_scenario_id_are_merged_so_their_agents_overlap():
  ego, other = track(y0=0.0), track(y0=1.0)
  row0 = scene([ego, track(y0=50)], exact_pred(ego))
  row1 = scene([other, track(y0=80)], exact_pred(other))
  both = dict(stack_scenes(row0, row1), object_id=np.array([[1, 2], [3, 4]]))
  assert metrics(dict(both, scenario_id=np.array(["a", "b"])))[V5]["OverlapRate"] == 0.0
  assert metrics(dict(both, scenario_id=np.array(["a", "a"])))[V5]["OverlapRate"] == 1.0
  # With the default ids (column index) both rows' targets have id 0: the op looks tracks
  # up by id, so both groups are scored against the later one and skip each other.
  merged = metrics(dict(stack_scenes(row0, row1), scenario_id=np.array(["a", "a"])))
  assert merged[V5]["OverlapRate"] == 0.0
  assert merged[V15]["minADE"] == pytest.approx(np.mean([1.0, 0.0]), rel=1e-5)


def test_slot_of_agent_without_valid_state_is_scored_against_first_valid_track():
  first, ghost = track(y0=0.0), track(y0=30.0)
  valid = np.ones((2, 91), bool)
  valid[1] = False
  r = metrics(scene([first, ghost], exact_pred(first), groups=[[1]], valid=valid))
  assert r[V15]["minADE"] == 0.0


def test_leaderboard_averages_steps_then_present_types():
  a, b = track(y0=0.0), track(y0=40.0)
  pred = np.concatenate([exact_pred(a) + [1.0, 0.0], exact_pred(b) + [3.0, 0.0]])
  r = metrics(scene([a, b], pred, types=[1, 2]))
  assert r["leaderboard"]["minADE"] == pytest.approx(2.0)  # (1 + 3) / 2; cyclist absent
  assert r["leaderboard"]["minFDE"] == pytest.approx(2.0)


def test_op_abort_conditions_raise_value_error():
  a = track()
  good = scene([a], exact_pred(a))
  with pytest.raises(ValueError, match="object_type"):
    metrics(dict(good, object_type=np.array([[7]])))
  with pytest.raises(ValueError, match="indices"):
    metrics(dict(good, prediction_ground_truth_indices=np.array([[[3]]])))
  with pytest.raises(ValueError, match="steps"):
    metrics(dict(good, prediction_trajectory=good["prediction_trajectory"][..., :15, :]))
  with pytest.raises(ValueError, match="NaN"):
    metrics(dict(good, prediction_score=np.array([[[np.nan]]], np.float32)))
