# @package _global_
# Mamba2 on cruise control: d_state 8 (the paper's reference size).
backbone:
  kwargs:
    d_state: 8
