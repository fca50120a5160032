# The CPU study (python -m safe_metarl.study, make study): the paper's grid on this
# 2-core machine. Budgets per task in frames (environment steps over all envs), chosen from
# the training speed measured here with the filter of docs/filter.md (see docs/results.md).
budgets:
  cruise: 600_000
  docking: 1_000_000
  docking_adversarial: 1_000_000
  inspection: 300_000
  inspection_adversarial: 300_000
groups:
  - algos: [ppo]
    backbones: [lstm, gru, mamba2, mlp]
    tasks: ${tasks:}                   # every registered task
    seeds: [0]
  - algos: [sac]
    backbones: [lstm, gru, mamba2]
    tasks: ${tasks:cooperative}
    seeds: [0]
  - algos: [ppo]                       # the seed study (mean and spread across seeds)
    backbones: [lstm, gru, mamba2, mlp]
    tasks: [docking, inspection]
    seeds: [1, 2]
