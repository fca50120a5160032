name: gru
hidden_size: 64            # matched across backbones for a fair comparison
num_layers: 1
mlp_cells: [64, 64]        # feature extractor before the sequence module
kwargs: {}
