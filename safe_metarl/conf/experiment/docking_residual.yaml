# @package _global_
# The best docking configuration (docs/results.md, "Residual learning on a guidance law"):
# PPO learns a residual on the docking_guidance teacher (task.prior), which is the filter's
# prior, on the wedge barrier. Its departures from the paper's docking task: the action
# carries a nominal thrust (task.nominal_control) and is a residual on a hand-written law;
# the cone is written as two half-planes (the same set). The evaluation is the paper's:
# the 500-case bank, noise and the DA margin on, docking at 3 m and 0.5 m/s.
#   python -m safe_metarl.train experiment=docking_residual seed=1 eval.bank_seed=31337
#   python -m safe_metarl.train experiment=docking_residual backbone=gru
defaults:
  - override /algo: ppo
  - override /task: docking
  - override /backbone: mlp
total_frames: 1_000_000
num_envs: 32
checkpoint_every_frames: 100_000
eval:
  episodes: 500
  bank_seed: 2026
  at_end: true
task:
  nominal_control: true
  prior: docking_guidance
  prior_scale: 0.1           # residual: +-0.1 of the action box (gains x0.7-1.4, thrust +-0.1 u_max)
  settings:
    barrier: wedge
  fixed_gains:               # the baseline's fixed gains on both edges (the paper's filter, no prior)
    theta: [[1.0, 0.3, 0.3], [1.0, 0.3, 0.3]]
  reward:
    w_goal: 10
    w_progress: 0.05
algo:
  entropy_coef: 0
  privileged_critic: true
  init_scale: 0.1            # std 0.1 of the residual: 1 % of u_max in thrust
  lr: 3.0e-5
  burn_in_state: stored
