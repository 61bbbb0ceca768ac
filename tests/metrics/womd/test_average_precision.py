"""The op's AP integration on hand-computed precision/recall curves."""

import numpy as np
import pytest

from pnf_jax.metrics.womd.average_precision import (average_precision,
                                               leave_block_out_average_precisions)


def test_all_point_envelope_area():
  # TP, FP, TP, FP with G = 3: p = 1, .5, .667, .5; r = 1/3, 1/3, 2/3, 2/3.
  ap = average_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 0], bool), 3)
  assert ap == pytest.approx(1 / 3 * 1 + 1 / 3 * (2 / 3), rel=1e-6)


def test_unreached_recall_counts_zero_and_only_fps_give_zero():
  assert average_precision(np.array([0.5]), np.array([True]), 4) == pytest.approx(0.25)
  assert average_precision(np.array([0.5, 0.4]), np.array([False, False]), 2) == 0.0
  assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0


def test_ties_sort_false_positives_first_regardless_of_input_order():
  for tp in ([True, False], [False, True]):
    assert average_precision(np.array([0.5, 0.5]), np.array(tp), 1) == pytest.approx(0.5)


@pytest.mark.parametrize("seed", range(5))
def test_leave_block_out_aps_equal_the_ap_of_each_block_left_out(seed):
  rng = np.random.default_rng(seed)
  n, blocks = 60, 4
  scores = rng.integers(0, 8, n).astype(np.float32) / 8  # many ties
  tp = rng.random(n) < 0.4
  block = rng.integers(0, blocks, n)
  num_gt = np.array([int(tp[block != j].sum()) + 3 for j in range(blocks)])  # some unreached
  got = leave_block_out_average_precisions(scores, tp, block, num_gt)
  for j in range(blocks):
    keep = block != j
    assert got[j] == pytest.approx(average_precision(scores[keep], tp[keep], num_gt[j]),
                                   rel=1e-6, abs=1e-7)
  # A block holding every sample leaves nothing: AP 0.
  assert leave_block_out_average_precisions(scores, tp, np.zeros(n, int), num_gt[:2])[0] == 0.0
