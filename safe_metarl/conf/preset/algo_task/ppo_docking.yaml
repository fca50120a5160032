# @package _global_
# PPO on docking: rollout 100, burn-in 20, lr 3e-4, gamma 0.995 (paper's reference values).
algo:
  rollout_len: 100
  chunk_len: 50
  burn_in: 20
  lr: 3.0e-4
  gamma: 0.995
