# Memoryless baseline: same interface, no recurrent state.
name: mlp
hidden_size: 64
num_layers: 1
mlp_cells: [64, 64]
kwargs: {}
