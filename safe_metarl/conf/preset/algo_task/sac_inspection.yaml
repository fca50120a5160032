# @package _global_
# SAC on inspection: long horizon (1224 steps of 10 s), so the longer burn-in and the
# shorter discount of the PPO preset; a slower critic for the sparse coverage reward.
algo:
  burn_in: 100
  chunk_len: 100
  gamma: 0.99
  lr: 3.0e-4
  batch_size: 16
