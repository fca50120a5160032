# Adaptive cruise control (1-D), the paper's Table 1/2 values; see safe_metarl.systems.cruise.
name: cruise
iccbf_order: 2             # N: b_0..b_N, gains theta_0..theta_N per barrier
theta_range: [0.01, 10.0]  # log-uniform range of every class-K gain
cv_range: [0.01, 10.0]     # log-uniform range of the CLF gain c_V
nominal_control: false
noise: true                # state and thrust noise of Table 2
randomize_params: true     # hidden parameters of Table 1
settings: {}               # overrides of EnvSettings fields (dt, horizon, substeps, ...)
reward: {}                 # overrides of RewardWeights (w_u, w_fail, w_h, w_V, rho_V)
fixed_gains:               # the fixed-gain ICCBF baseline (policy=fixed)
  theta: [[0.5, 0.5, 0.5]]
  cv: 0.1
