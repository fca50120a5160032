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
  # filter.margin_reuse stays 1 (an expansion per substep): one expansion for 2 / 3 / 5
  # substeps failed the first QP of 1 / 6 / 48 of the 500 bank cases (0 at 1), session 19
