# @package _global_
# PPO on cruise control. The policy starts at the fixed gains (task.init_at_fixed_gains), which
# sit near the fuel optimum of constant gains, so what there is to learn is small (a grid over
# constant gains bounds it at ~5 %, most of it from a lower CLF gain c_V) and the settings
# below are about seeing a small, delayed effect through the returns' noise:
# - lmbda 0.99: with GAE's 0.95 the advantage looks ~20 steps ahead and trusts the critic
#   beyond; a class-K gain that brakes less now and more later then looks good, and PPO drifts
#   to more fuel (measured: 0.474 at 600k frames); 0.99 turns the drift around (0.460).
# - init_scale per dimension [theta_0, theta_1, theta_2, c_V]: the class-K gains start narrow
#   (0.05: their feasible set is thin), the CLF gain wide (0.3: its row has a slack, so it can
#   never make the QP infeasible, and its per-step effect on fuel is ~10x smaller).
# - lr 1e-4 decaying linearly and no entropy bonus: with the paper's 0.01 the spread keeps
#   growing on long runs (policy entropy -7 -> -3 over 1.3M frames, training episodes
#   100 % -> 89 % safe).
# Measured (seed 0, 500 cases, paired against the fixed gains on the same cases): see
# docs/algorithms/ppo.md.
total_frames: 600_000
algo:
  lmbda: 0.99
  init_scale: [0.05, 0.05, 0.05, 0.3]
  lr: 1.0e-4
  lr_schedule: linear
  entropy_coef: 0.0
