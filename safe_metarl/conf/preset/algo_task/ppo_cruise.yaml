# @package _global_
# PPO on cruise control. The policy starts at the fixed gains (task.init_at_fixed_gains), which
# sit near the fuel optimum of constant gains: a narrow start (std 0.05), a decaying lr and no
# entropy bonus keep it there while it learns. With the paper's entropy coefficient 0.01 the
# spread keeps growing on long runs (policy entropy -7 -> -3 over 1.3M frames, the safe rate
# of training episodes 100 % -> 89 %, return -7 -> -13): the bonus is the one consistent
# gradient on the spread, and the feasible set of gains is thin.
# Measured at 300k frames (seed 0, 500 cases, all 100 % safe): fuel 0.466 g0*s (fixed gains
# 0.464); 0.473 with the entropy bonus; 0.517 with init_scale 0.1 and a constant 3e-4.
algo:
  init_scale: 0.05
  lr: 1.0e-4
  lr_schedule: linear
  entropy_coef: 0.0
