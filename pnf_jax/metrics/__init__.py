"""Motion-forecasting metrics that reproduce the official implementations.

- `womd`: the WOMD `MotionMetrics` op (minADE, minFDE, miss rate, overlap rate, mAP, soft mAP
  per object type and horizon, plus the leaderboard average), a one-call host function, the
  jitted per-batch part and a mergeable streaming accumulator.
- `nuscenes`: the nuScenes devkit's MinADEK / MinFDEK / MissRateTopK_2.

Neither imports tensorflow.
"""
