# @package _global_
# Mamba2 on inspection: d_state 32, headdim 64 (the paper's reference sizes).
backbone:
  kwargs:
    d_state: 32
    headdim: 64
