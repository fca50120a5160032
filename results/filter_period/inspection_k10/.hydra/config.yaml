algo:
  name: ppo
  lr: 5.0e-05
  lr_schedule: constant
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.01
  critic_coef: 0.5
  rollout_len: 612
  chunk_len: 102
  burn_in: 100
  minibatch_chunks: 16
  epochs: 10
  max_grad_norm: 0.5
  target_kl: 0.03
  reward_scale: 0.1
  init_scale: 0.1
  privileged_critic: false
  bootstrap_truncation: true
  max_scale: null
  noise_period: 1
backbone:
  name: gru
  hidden_size: 64
  num_layers: 1
  mlp_cells:
  - 256
  - 256
  - 256
  kwargs: {}
task:
  name: inspection
  iccbf_order: 2
  infimum_smoothing: 1.0e-09
  theta_range:
  - 0.0001
  - 1.0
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
filter:
  qp: batched
  margin: da
  slack_weight: 100.0
  param_source: 'true'
  substeps: 10
logger:
  backend: csv
  project: safe_metarl
total_frames: 300000
num_envs: 32
seed: 0
device: cpu
threads: 1
progress: false
run_dir: ${hydra:runtime.output_dir}
checkpoint_every_frames: 100000
resume: true
eval:
  episodes: 20
  bank_seed: 2026
  at_end: true
  bank_file: null
  save_bank: false
  compare_fixed: false
policy: fixed
run_dir_in: null
save_trajectories: false
output_dir: ${hydra:runtime.output_dir}
