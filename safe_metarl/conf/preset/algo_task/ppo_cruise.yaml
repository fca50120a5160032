# @package _global_
# PPO on cruise control. The policy starts at the fixed gains (task.init_at_fixed_gains), which
# sit near the fuel optimum of constant gains: a narrow start (std 0.05) and a decaying lr
# keep it there while it learns. Measured at the default 300k frames (seed 0, 500 cases):
# fuel 0.473 g0*s against 0.517 with init_scale 0.1 and a constant 3e-4 (both 100 % safe).
algo:
  init_scale: 0.05
  lr: 1.0e-4
  lr_schedule: linear
