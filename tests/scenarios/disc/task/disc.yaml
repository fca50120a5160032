# The test tree's disc scenario (tests/scenarios/disc): reach it with
#   hydra.searchpath=[file://tests/scenarios/disc] task=disc
defaults:
  - /schema/task@_here_
  - _self_

name: disc
module: tests.scenarios.disc.env   # imported by the entry points: it registers the task
iccbf_order: 2
theta_range: [0.01, 10.0]
cv_range: [0.01, 10.0]
nominal_control: false
noise: true
randomize_params: true
settings:                  # null keeps the scenario default (tests/scenarios/disc/env.py)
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
  theta: [[1.0, 1.0, 1.0]]
  cv: 0.3
init_at_fixed_gains: true
