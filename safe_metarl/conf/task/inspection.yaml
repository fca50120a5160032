# Inspection of a spherical chief (3-D CW, keep-out, keep-in, Sun exclusion, 100 surface
# points); the paper's Table 1/2 values. The action adds a nominal thrust u_nom = a u_max
# that the QP minimally modifies (no CLF). See safe_metarl.systems.inspection and
# docs/scenarios/inspection.md.
defaults:
  - /schema/task@_here_
  - _self_

name: inspection
iccbf_order: 2             # N = 2 per barrier (all relative degree 2): the thrust bound enters at b_2; three gains each
infimum_smoothing: 1.0e-9  # floor of eps in the smooth infimum -sum_j u_max sqrt((L_g b_1)_j^2 + eps^2); the margin sizes eps per step from the box
theta_range: [1.0e-4, 2.0] # log-uniform range of every class-K gain (1/s; dt = 10 s); the top is past the
                           #   fixed theta_1 = 1.0 so that a policy can start there (session 18: with [1e-4, 1] it started at 0.794)
nominal_control: true      # 3 more action entries: the nominal thrust fraction
settings:                  # null keeps the scenario default (safe_metarl.envs.inspection)
  dt: null                 # control period, s (10)
  horizon: null            # steps per episode (1224, as the reference)
  substeps: null           # RK4 substeps per control step (5)
  n_points: null           # surface points (100)
  sun_barrier: cosine      # cos(fov/2) - cos theta_b: the paper's set without the angle's kink at theta_b = pi, where the angle's b_2 goes negative and the margin blows up (QP failures 11 -> 2 of 200; docs/scenarios/inspection.md); angle: the paper's theta_b - fov/2
  saturation: null         # executed command after thrust noise: ball (the paper's, default) | input_set
  qp_failure: null         # a QP failure: terminate (default) | continue (the reference code: fallback control, recorded, penalised)
reward:                    # null keeps the default RewardWeights of the scenario
  w_u: null                # fuel weight on ||u*|| in N (0.02)
  w_fail: null             # QP-failure penalty (10)
  w_h: null                # weight of max(0, -h), m or rad (1)
  w_cov: null              # reward per newly inspected point (0.1)
fixed_gains:               # python -m safe_metarl.tune task=inspection filter.margin=none (zero nominal
  theta: [[0.003, 1.0, 0.3], [0.003, 1.0, 0.3], [0.003, 1.0, 0.3]]  # thrust; results/tune/
  cv: null                 #   inspection_nomargin): 100 % safe, 0 QP failures, 100 % coverage, 20 cases
