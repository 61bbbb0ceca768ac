"""Average precision of scored hit/miss samples, as the WOMD op integrates it (METRICS.md A6)."""

from __future__ import annotations

import numpy as np


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_ground_truth: int
                      ) -> float:
  """VOC-style all-point AP of one bucket.

  Samples are sorted by score, descending, with false positives before true positives at
  equal scores (the op's comparator). Precision and recall are float32, as in the op; the
  area under the monotone precision envelope is summed in float64.

  Args:
    scores: [S] float32 confidences.
    true_positive: [S] bool.
    num_ground_truth: G, the number of groups that gave this bucket a result.

  Returns:
    AP in [0, 1]; 0.0 for no samples.
  """
  n = scores.shape[0]
  if n == 0:
    return 0.0
  scores = np.asarray(scores, np.float32)
  tp = np.asarray(true_positive, bool)
  order = np.lexsort((tp, -scores))  # primary: score desc; ties: FP (False) first
  positives = np.cumsum(tp[order]).astype(np.float32)
  precision = positives / np.arange(1, n + 1, dtype=np.float32)
  recall = positives / np.float32(num_ground_truth)
  # The op scans from the last sample back, and each strictly higher precision closes a
  # rectangle of the envelope: the "records" are the points whose precision exceeds that of
  # every later point.
  later_max = np.maximum.accumulate(precision[::-1])[::-1]
  later_max = np.concatenate([later_max[1:], [-np.inf]]).astype(np.float32)
  records = np.nonzero(precision > later_max)[0][::-1]  # descending index; starts with n-1
  if records[0] != n - 1:
    records = np.concatenate([[n - 1], records])
  p, r = precision[records], recall[records]
  widths = (r[:-1] - r[1:]).astype(np.float32)
  area = np.sum((p[:-1] * widths).astype(np.float32).astype(np.float64))
  return float(area + np.float64(np.float32(r[-1] * p[-1])))


def leave_block_out_average_precisions(scores: np.ndarray, true_positive: np.ndarray,
                                       sample_block: np.ndarray, num_ground_truth: np.ndarray
                                       ) -> np.ndarray:
  """The AP of one bucket with each block of samples left out, in one pass: [J].

  The area under the same monotone precision envelope as `average_precision` (each true
  positive adds 1/G of recall at the best precision at or after it), in float64 and summed in
  another order, so equal to it to float32 rounding. Used by the jackknife, whose J replicates
  would otherwise each sort and scan the bucket again.

  Args:
    scores: [S] confidences; true_positive: [S] bool.
    sample_block: [S] int, the block (in [0, J)) of each sample's scenario.
    num_ground_truth: [J], the number of groups left in the bucket without each block.

  Returns:
    [J] float64 APs; 0.0 where no sample is left.
  """
  num_blocks = num_ground_truth.shape[0]
  tp = np.asarray(true_positive, bool)
  order = np.lexsort((tp, -np.asarray(scores, np.float32)))
  tp = tp[order]
  kept = np.asarray(sample_block)[order][None, :] != np.arange(num_blocks)[:, None]  # [J,S]
  positives = np.cumsum(kept & tp, axis=1, dtype=np.float64)
  precision = np.where(kept, positives / np.maximum(np.cumsum(kept, axis=1), 1), 0.0)
  envelope = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
  area = np.sum(np.where(kept & tp, envelope, 0.0), axis=1)
  return area / np.maximum(np.asarray(num_ground_truth, np.float64), 1.0)
