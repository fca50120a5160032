# @package _global_
# Docking preset (the paper's Experimental Setup, reference sizes): matched d_model 32,
# feature extractors 2 x 128. Loaded for task=docking and task=docking_adversarial.
backbone:
  hidden_size: 32
  mlp_cells: [128, 128]
