# Adaptive cruise control (1-D), the paper's Table 1/2 values; see safe_metarl.systems.cruise.
defaults:
  - /schema/task@_here_
  - _self_

name: cruise
iccbf_order: 2             # N: b_0..b_N, gains theta_0..theta_N per barrier
settings:                  # null keeps the scenario default (safe_metarl.envs.cruise)
  dt: null                 # control period, s (0.1)
  horizon: null            # steps per episode (200 = 20 s)
  substeps: null           # RK4 substeps per control step (10)
  saturation: null         # executed command after thrust noise: ball (the paper's, default) | input_set
  qp_failure: null         # a QP failure: terminate (default) | continue (the reference code: fallback control, recorded, penalised)
reward:                    # null keeps the default RewardWeights of the scenario
  w_u: null                # fuel weight on ||u*|| (1.0)
  w_fail: null             # QP-failure penalty (100)
  w_h: null                # weight of max(0, -h) (10)
  w_V: null                # terminal CLF penalty weight (0.1)
  rho_V: null              # CLF convergence threshold (1.0)
fixed_gains:               # the fixed-gain ICCBF baseline (policy=fixed); chosen by a grid
  theta: [[1.0, 1.0, 0.1]] #   search for the least fuel with no QP failure on a tuning bank
  cv: 0.03                 #   (bank_seed 777, 200 cases) separate from the evaluation bank
