# Docking against a chief that steers its spin rate to reduce the chaser's safety (the
# paper's adversary); the filter is told the rate one step late. Horizon 100 s.
# See safe_metarl.envs.docking.DockingAdversarialEnv and docs/scenarios/adversarial.md.
defaults:
  - /schema/task@_here_
  - _self_

name: docking_adversarial
iccbf_order: 2             # N = 2, as the cooperative task (see docking.yaml)
infimum_smoothing: 1.0e-9
tune_rule: completion
settings:                  # null keeps the scenario default (safe_metarl.envs.docking)
  dt: null                 # control period, s (0.1)
  horizon: null            # steps per episode (1000 = 100 s)
  substeps: null           # RK4 substeps per control step (4)
  init_cone_fraction: null # (0.7)
  dock_radius: null        # m (3.0)
  dock_speed: null         # m/s (0.5)
  success: null            # success rule: dock (3 m, 0.5 m/s; default) | clf (the reference code's V <= rho_V)
  barrier: null            # the cone's barrier: cosine (the paper's h, default) | scaled (||r_cp|| h, in m: same cone, no vanishing gradient on the axis) | wedge (two half-planes, one per edge: 3 gains each, fixed_gains.theta two rows)
  omega_step: null         # the adversary's probe and rate step, rad/s (0.02 deg/s)
  omega_max: null          # its largest spin rate, rad/s (0.7 deg/s; the smallest is 0)
  saturation: null         # executed command after thrust noise: ball (the paper's, default) | input_set
  qp_failure: null         # a QP failure: terminate (default) | continue (the reference code: fallback control, recorded, penalised)
reward:
  w_u: null
  w_fail: null
  w_h: null
  w_V: null
  rho_V: null
  w_goal: null
  w_progress: null
fixed_gains:               # python -m safe_metarl.tune task=docking_adversarial tune.episodes=30
  theta: [[1.0, 0.3, 0.3]] #   (results/tune/docking_adversarial, 81 points, margin and noise on): no point
  cv: 0.1                  #   is fully safe; the best (96.7 % safe, 3.3 % QP failures) is the cooperative one
