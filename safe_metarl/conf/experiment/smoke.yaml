# @package _global_
# A tiny version of the paper's grid: `python -m safe_metarl.train -m experiment=smoke`.
# Every algo x backbone cell on cruise control for a few hundred frames.
total_frames: 240
num_envs: 3
progress: false
checkpoint_every_frames: 0
algo:
  rollout_len: 40
  chunk_len: 20
  burn_in: 5
backbone:
  hidden_size: 16           # Mamba2: expand * d_model must be a multiple of headdim (32)
  mlp_cells: [8]
task:
  settings:
    horizon: 40
eval:
  episodes: 8
hydra:
  sweeper:
    params:
      algo: ppo,sac
      backbone: lstm,gru,mamba2,mlp
      task: cruise
  sweep:
    dir: multirun/smoke/${now:%Y-%m-%d_%H-%M-%S}
