"""A training config small enough for a test: a few hundred frames of PPO on cruise control.

Append overrides to change it (``[*TINY, "total_frames=240"]``): Hydra keeps the last
value given for a key.
"""

TINY = [
    "total_frames=120",
    "num_envs=3",
    "algo.rollout_len=40",
    "algo.chunk_len=20",
    "algo.burn_in=5",
    "backbone.hidden_size=8",
    "backbone.mlp_cells=[8]",
    "eval.episodes=6",
    "task.settings.horizon=40",
    "progress=false",
]
