algo:
  name: sac
  lr: 0.001
  actor_lr: 2.0e-05
  alpha_lr: 0.0003
  gamma: 0.995
  tau: 0.005
  alpha_init: 0.0001
  min_alpha: 0.0
  target_entropy: -12
  chunk_len: 50
  burn_in: 20
  batch_size: 32
  buffer_size: 100000
  init_random_frames: 2048
  train_freq: 16
  gradient_steps: 4
  max_grad_norm: 1.0
  reward_scale: 1.0
  init_scale: 0.05
  checkpoint_buffer: true
  checkpoint_buffer_max_mb: 1024
  privileged_critic: false
  max_scale: 0.1
  noise_period: 1
  lmbda: 0.95
  anchor_coef:
  - 10.0
  - 10.0
  - 10.0
  - 0.0
backbone:
  name: gru
  hidden_size: 64
  num_layers: 1
  mlp_cells:
  - 64
  - 64
  kwargs: {}
task:
  name: cruise
  iccbf_order: 2
  theta_range:
  - 0.01
  - 10.0
  cv_range:
  - 0.01
  - 10.0
  nominal_control: false
  noise: true
  randomize_params: true
  settings:
    dt: null
    horizon: null
    substeps: null
    saturation: null
  reward:
    w_u: null
    w_fail: null
    w_h: null
    w_V: null
    rho_V: null
  fixed_gains:
    theta:
    - - 1.0
      - 1.0
      - 0.1
    cv: 0.03
  init_at_fixed_gains: true
filter:
  qp: batched
  margin: da
  slack_weight: 100.0
  param_source: 'true'
  substeps: 1
logger:
  backend: csv
  project: safe_metarl
total_frames: 600000
num_envs: 32
seed: 0
device: cpu
threads: 1
progress: false
progress_interval_s: 30
run_dir: /work/wt-study/results/study/sac/gru/cruise/seed0
checkpoint_every_frames: 100000
resume: true
eval:
  episodes: 500
  bank_seed: 2026
  at_end: true
  bank_file: null
  save_bank: false
  compare_fixed: true
  every_frames: 0
  periodic_episodes: 32
