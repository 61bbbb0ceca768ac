"""Random WOMD metric inputs in the op's layout that exercise its rules (test helper).

Agents drive, turn and U-turn in a small area so boxes overlap; predictions are the GT plus
noise at scales around the miss thresholds (plus exact copies), with tied, negative and
more-than-6 scores, invalid steps with the dataset's -1 fill, masked slots, joint groups,
slots pointing at agents with no valid state, and rows sharing a scenario id.
"""

from __future__ import annotations

import numpy as np

SIZES = {0: (4.0, 2.0), 1: (4.5, 2.0), 2: (0.8, 0.8), 3: (1.8, 0.7), 4: (2.0, 1.0)}


def random_case(seed: int, batch: int = 3, agents: int = 6, groups: int = 3, per_group: int = 1,
                modes: int = 6, p_invalid: float = 0.1, duplicate_ids: bool = False,
                negative_scores: bool = False) -> dict:
  rng = np.random.default_rng(seed)
  b, a, m, n, k = batch, agents, groups, per_group, modes
  otype = rng.choice([1, 1, 2, 3, 4, 0], size=(b, a)) if seed % 3 else rng.integers(1, 4, (b, a))
  pos = rng.uniform(-12, 12, (b, a, 2))
  head = rng.uniform(-np.pi, np.pi, (b, a))
  speed = (rng.choice([0.0, 0.5, 1.4, 3.0, 8.0, 11.0, 14.0], size=(b, a))
           * rng.uniform(0.8, 1.2, (b, a)))
  yaw_rate = rng.choice([0.0, 0.0, 0.1, -0.1, 0.4, -0.4], size=(b, a))
  gt = np.zeros((b, a, 91, 7), np.float32)
  for t in range(91):
    ht = head + yaw_rate * (t - 10) * 0.1
    if t == 0:
      xy = pos - 1.0 * speed[..., None] * np.stack([np.cos(head), np.sin(head)], -1)
    else:
      xy = xy + 0.1 * speed[..., None] * np.stack([np.cos(ht), np.sin(ht)], -1)
    gt[:, :, t, 0:2] = xy
    gt[:, :, t, 4] = ht
    gt[:, :, t, 5] = speed * np.cos(ht)
    gt[:, :, t, 6] = speed * np.sin(ht)
  sizes = np.array([SIZES[int(o)] for o in otype.reshape(-1)]).reshape(b, a, 2)
  gt[..., 2:4] = sizes[:, :, None, :]
  gt[..., 4] = np.arctan2(np.sin(gt[..., 4]), np.cos(gt[..., 4]))
  valid = rng.random((b, a, 91)) > p_invalid
  valid[rng.random((b, a)) < 0.1] = False  # some agents have no valid state at all
  gt[~valid] = -1.0  # the dataset's fill value
  idx = np.stack([rng.permutation(a)[: m * n].reshape(m, n) for _ in range(b)])
  mask = rng.random((b, m, n)) > 0.15
  truth = gt[:, :, 15::5, :2]  # [B,A,16,2]
  pred = np.zeros((b, m, k, n, 16, 2), np.float32)
  for bi in range(b):
    for mi in range(m):
      for ki in range(k):
        scale = rng.choice([0.0, 0.3, 1.0, 2.0, 4.0])
        for ni in range(n):
          base = truth[bi, idx[bi, mi, ni]]
          base = np.where(base == -1.0, rng.uniform(-12, 12, base.shape), base)
          pred[bi, mi, ki, ni] = base + scale * rng.normal(size=(16, 2))
  score = np.round(rng.random((b, m, k)), 1).astype(np.float32)  # ties
  if negative_scores:
    score = np.log(np.maximum(score, 0.05)).astype(np.float32)
  oid = (rng.permutation(1000)[:a][None].repeat(b, 0) if seed % 2 else
         np.broadcast_to(np.arange(a), (b, a))).astype(np.int64)
  sid = np.array([f"s{i}" for i in range(b)])
  if duplicate_ids and b > 1:
    sid[1] = sid[0]
  return {"prediction_trajectory": pred, "prediction_score": score,
          "ground_truth_trajectory": gt, "ground_truth_is_valid": valid,
          "prediction_ground_truth_indices": idx.astype(np.int64),
          "prediction_ground_truth_indices_mask": mask, "object_type": otype.astype(np.int64),
          "object_id": oid, "scenario_id": sid}


def case_suite() -> list[dict]:
  """The cases compared against the official op."""
  cases = []
  for seed in range(24):
    cases.append(random_case(
        seed, batch=2 + seed % 3, agents=5 + seed % 4, groups=1 + seed % 3,
        per_group=2 if seed % 4 == 3 else 1, modes=[6, 8, 4, 6, 1, 6][seed % 6],
        duplicate_ids=seed % 5 == 4, negative_scores=seed % 6 == 5))
  for seed in range(100, 104):  # larger pools for mAP
    cases.append(random_case(seed, batch=6, agents=12, groups=5, modes=6,
                             per_group=2 if seed == 103 else 1))
  return cases
