# @package _global_
# Inspection preset (the paper's Experimental Setup, reference sizes): matched d_model 64,
# feature extractors 3 x 256. Loaded for task=inspection and task=inspection_adversarial.
backbone:
  hidden_size: 64
  mlp_cells: [256, 256, 256]
