# @package _global_
# PPO on inspection: rollout 612 (half an episode), burn-in 100, lr 5e-5, gamma 0.99
# (paper's reference values). Chunks of 102 steps: 612 = 6 x 102.
algo:
  rollout_len: 612
  chunk_len: 102
  burn_in: 100
  lr: 5.0e-5
  gamma: 0.99
  minibatch_chunks: 16
