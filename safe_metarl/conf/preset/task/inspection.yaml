# @package _global_
# Inspection preset (the paper's Experimental Setup, reference sizes): matched d_model 64,
# feature extractors 3 x 256. Loaded for task=inspection and task=inspection_adversarial.
backbone:
  hidden_size: 64
  mlp_cells: [256, 256, 256]
filter:
  # not yet the margin: at the paper's 10 s period the sound margin asks more than 1 N can
  # give (every QP infeasible); filter.margin=da filter.substeps=10 is feasible (docs/filter.md)
  # but costs about 8x the filter per policy step, too slow for training here so far
  margin: none
