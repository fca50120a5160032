total_frames: 300000
num_envs: 32
seed: 2
device: cpu
threads: 1
allocator: tuned
progress: false
progress_interval_s: 30.0
run_dir: ${hydra:runtime.output_dir}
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
  name: ppo
  gamma: 0.99
  chunk_len: 102
  burn_in: 100
  noise_period: 1
  lr: 5.0e-05
  lr_schedule: constant
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0
  critic_coef: 0.5
  rollout_len: 612
  minibatch_chunks: 16
  epochs: 10
  max_grad_norm: 0.5
  target_kl: 0.03
  reward_scale: 0.1
  bootstrap_truncation: true
  burn_in_state: zero
  privileged_critic: false
  init_scale: 0.05
  max_scale: null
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
  hidden_size: 64
  num_layers: 1
  mlp_cells:
  - 256
  - 256
  - 256
  kwargs:
    d_state: 32
    headdim: 64
    expand: 2
    d_conv: 4
    chunk_size: 32
task:
  name: inspection
  module: null
  iccbf_order: 2
  theta_range:
  - 0.0001
  - 2.0
  cv_range:
  - 0.01
  - 10.0
  nominal_control: true
  noise: true
  randomize_params: true
  settings:
    dt: null
    horizon: null
    substeps: null
    n_points: null
    sun_barrier: cosine
    saturation: null
    qp_failure: null
  reward:
    w_u: null
    w_fail: null
    w_h: null
    w_cov: null
  fixed_gains:
    theta:
    - - 0.003
      - 1.0
      - 0.3
    - - 0.003
      - 1.0
      - 0.3
    - - 0.003
      - 1.0
      - 0.3
    cv: null
  init_at_fixed_gains: true
  infimum_smoothing: 1.0e-09
  tune_rule: fuel
  prior: null
  prior_options: {}
  prior_scale: 0.1
filter:
  qp: batched
  margin: da
  slack_weight: 100.0
  param_source: 'true'
  state_source: measured
  robust: null
  robust_model_error: true
  substeps: 10
  margin_reuse: 1
logger:
  backend: csv
  project: safe_metarl
  mode: offline
  group: null
