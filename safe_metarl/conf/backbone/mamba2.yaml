# Pure-PyTorch Mamba2 (SSD); d_model = hidden_size, matched to the RNNs.
name: mamba2
hidden_size: 64
num_layers: 1
mlp_cells: [64, 64]
kwargs:
  d_state: 16
  headdim: 32
  expand: 2
  d_conv: 4
  chunk_size: 32
