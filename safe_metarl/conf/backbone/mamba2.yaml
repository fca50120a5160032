# Pure-PyTorch Mamba2 (SSD); d_model = hidden_size, matched to the RNNs.
defaults:
  - /schema/backbone@_here_
  - _self_

name: mamba2
kwargs:
  d_state: 16
  headdim: 32
  expand: 2
  d_conv: 4
  chunk_size: 32
