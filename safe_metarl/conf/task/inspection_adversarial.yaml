# Inspection of a chief that pushes the deputy outward with a per-episode budget
# dv_total ~ U(0.5, 5) m/s spread evenly over the horizon (the paper's adversary).
# See safe_metarl.envs.inspection.InspectionAdversarialEnv and docs/scenarios/adversarial.md.
defaults:
  - /schema/task@_here_
  - _self_

name: inspection_adversarial
iccbf_order: 2             # N = 2, as the cooperative task (see inspection.yaml)
infimum_smoothing: 1.0e-9
theta_range: [1.0e-4, 2.0] # as the cooperative task (see inspection.yaml)
nominal_control: true
settings:                  # null keeps the scenario default (safe_metarl.envs.inspection)
  dt: null                 # control period, s (10)
  horizon: null            # steps per episode (1224); the push is spread over it
  substeps: null           # RK4 substeps per control step (5)
  n_points: null           # surface points (100)
  sun_barrier: cosine      # cos(fov/2) - cos theta_b: the paper's set without the angle's kink at theta_b = pi, where the angle's b_2 goes negative and the margin blows up (QP failures 11 -> 2 of 200; docs/scenarios/inspection.md); angle: the paper's theta_b - fov/2
  saturation: null         # executed command after thrust noise: ball (the paper's, default) | input_set
  qp_failure: null         # a QP failure: terminate (default) | continue (the reference code: fallback control, recorded, penalised)
reward:
  w_u: null
  w_fail: null
  w_h: null
  w_cov: null
fixed_gains:               # tuned against the push too (results/tune/inspection_adversarial_nomargin, margin off,
                           #   20 cases): the cooperative task's gains win, 100 % safe, 0 QP failures, 96.8 % coverage
  theta: [[0.003, 1.0, 0.3], [0.003, 1.0, 0.3], [0.003, 1.0, 0.3]]
  cv: null
