# @package _global_
# SAC on docking: the cruise preset's recipe (conf/preset/algo_task/sac_cruise.yaml, the
# reasons are there), which holds SAC inside the filter's feasible set. Without it SAC +
# LSTM and SAC + GRU ended 100 % of the 500 bank cases in a failed QP after 1 M frames
# (session 9-10; results/archive/sac_docking_unanchored/). With it, a 150 k-frame probe of
# SAC + LSTM (session 10): 96.6 % safe (the fixed gains 96.0 %), 0 % docked, 17 % less fuel
# than the fixed gains (paired, less on 97 % of the cases): the paper's LSTM + SAC pattern
# (98.2 % safe, 0 % docked). The anchor holds the class-K gains near the fixed ones, so this
# SAC does not schedule them: it cannot dock where the fixed gains do not.
algo:
  min_alpha: 0.0
  alpha_init: 1.0e-4
  target_entropy: -12
  reward_scale: 1.0
  init_scale: 0.05
  max_scale: 0.1
  actor_lr: 2.0e-5
  lmbda: 0.95
  anchor_coef: [10.0, 10.0, 10.0, 0.0]
