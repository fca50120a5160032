total_frames: 1000000
num_envs: 32
seed: 0
device: cpu
threads: 1
allocator: tuned
progress: false
progress_interval_s: 30.0
run_dir: /work/main/results/study/sac/mamba2/docking/seed0
checkpoint_every_frames: 100000
resume: true
eval:
  episodes: 500
  bank_seed: 2026
  at_end: true
  bank_file: null
  save_bank: false
  compare_fixed: true
  fixed_cache: results/fixed_cache
  partial_every_s: 600.0
  every_frames: 0
  periodic_episodes: 32
algo:
  name: sac
  gamma: 0.995
  chunk_len: 50
  burn_in: 20
  noise_period: 1
  lr: 0.001
  actor_lr: 2.0e-05
  alpha_lr: 0.0003
  tau: 0.005
  alpha_init: 0.0001
  min_alpha: 0.0
  target_entropy: -12
  batch_size: 32
  buffer_size: 100000
  init_random_frames: 2048
  train_freq: 16
  gradient_steps: 4
  max_grad_norm: 1.0
  reward_scale: 1.0
  checkpoint_buffer: true
  checkpoint_buffer_max_mb: 1024.0
  lmbda: 0.95
  anchor_coef:
  - 10.0
  - 10.0
  - 10.0
  - 0.0
  privileged_critic: false
  init_scale: 0.05
  max_scale: 0.1
  clone:
    teacher: null
    options: {}
    frames: 100000
    epochs: 30
    lr: 0.001
    minibatch_chunks: 64
    critic: true
backbone:
  name: mamba2
  hidden_size: 32
  num_layers: 1
  mlp_cells:
  - 128
  - 128
  kwargs:
    d_state: 16
    headdim: 32
    expand: 2
    d_conv: 4
    chunk_size: 32
task:
  name: docking
  module: null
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
    init_cone_fraction: null
    dock_radius: null
    dock_speed: null
    success: null
    barrier: null
    saturation: null
    qp_failure: null
  reward:
    w_u: null
    w_fail: null
    w_h: null
    w_V: null
    rho_V: null
    w_goal: 10
    w_progress: 0.05
  fixed_gains:
    theta:
    - - 1.0
      - 0.3
      - 0.3
    cv: 0.03
  init_at_fixed_gains: true
  infimum_smoothing: 1.0e-09
  tune_rule: completion
  prior: null
  prior_options: {}
  prior_scale: 0.1
filter:
  qp: batched
  margin: da
  slack_weight: 1000000.0
  param_source: 'true'
  state_source: measured
  robust: null
  robust_model_error: true
  substeps: 1
  margin_reuse: 1
logger:
  backend: csv
  project: safe_metarl
  mode: offline
  group: null
