# Planar docking with a spinning chief (2-D CW, rotating line-of-sight cone), the paper's
# Table 1/2 values in SI units; see safe_metarl.systems.docking and docs/scenarios/docking.md.
defaults:
  - /schema/task@_here_
  - _self_

name: docking
iccbf_order: 2             # N = 2 (the cone's relative degree): the thrust bound enters at b_2; gains theta_0..theta_2
infimum_smoothing: 1.0e-9  # floor of eps in the smooth infimum -u_max sqrt(|L_g b_1|^2 + eps^2), (1/s)/N; the margin sizes eps per step from the box
tune_rule: completion      # python -m safe_metarl.tune: the most docked among fully safe, failure-free gains, then the least fuel
settings:                  # null keeps the scenario default (safe_metarl.envs.docking)
  dt: null                 # control period, s (0.1)
  horizon: null            # steps per episode (500 = 50 s)
  substeps: null           # RK4 substeps per control step (4)
  init_cone_fraction: null # initial p_y within this fraction of the cone half-width (0.7)
  dock_radius: null        # success: ||r_cp|| <= dock_radius, m (3.0)
  dock_speed: null         #   and speed relative to the port <= dock_speed, m/s (0.5)
  success: null            # success rule: dock (3 m, 0.5 m/s; default) | clf (the reference code's V <= rho_V)
  barrier: null            # the cone's barrier: cosine (the paper's h, default) | scaled (||r_cp|| h, in m: same cone, no vanishing gradient on the axis) | wedge (two half-planes, one per edge: 3 gains each, fixed_gains.theta two rows)
  saturation: null         # executed command after thrust noise: ball (the paper's, default) | input_set
  qp_failure: null         # a QP failure: terminate (default) | continue (the reference code: fallback control, recorded, penalised)
reward:                    # null keeps the default RewardWeights of the scenario
  w_u: null                # fuel weight on ||u*|| in N (1e-4)
  w_fail: null             # QP-failure penalty (10)
  w_h: null                # weight of max(0, -h) (100; h is a cosine difference, <= 0.015)
  w_V: null                # terminal CLF penalty weight (0.01 per (m/s)^2)
  rho_V: null              # CLF convergence threshold, (m/s)^2 (0.03, as the reference)
  w_goal: null             # paid once on docking (0; training aid, not the paper's; see RewardWeights)
  w_progress: null         # per metre of approach to the port (0; potential-based shaping, training aid)
fixed_gains:               # python -m safe_metarl.tune task=docking (results/tune/docking/tune.json):
  theta: [[1.0, 0.3, 0.3]] #   tuning bank seed 777, 30 cases, margin on, noise on; rule "completion":
  cv: 0.1                  #   fully safe, no QP failure, then least fuel (no safe constant gains dock)
