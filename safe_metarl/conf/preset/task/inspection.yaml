# @package _global_
# Inspection preset (the paper's Experimental Setup, reference sizes): matched d_model 64,
# feature extractors 3 x 256. Loaded for task=inspection and task=inspection_adversarial.
backbone:
  hidden_size: 64
  mlp_cells: [256, 256, 256]
filter:
  # the sound margin at the paper's 10 s policy period needs the filter to re-solve every
  # 1 s: with the tuned fixed gains, substeps 1 / 5 / 10 gave 100 % / 60 % / 0 % episodes
  # ending in a QP failure (docs/filter.md); the policy still acts every 10 s
  margin: da
  substeps: 10
  # one DA expansion per 5 of those substeps (its box covers 5 s; the substeps in between
  # reuse its bounds, SafetyFilter(margin_reuse)): 1.9x (32 envs) to 3.3x (512) cheaper
  # env steps than an expansion per substep; first step of 100 bank cases: no barrier row
  # infeasible, against 64 of 100 with one expansion for all 10 s (session 19, docs/filter.md)
  margin_reuse: 5
