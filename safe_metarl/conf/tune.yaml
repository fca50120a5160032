# `python -m safe_metarl.tune task=T`: grid search of the fixed-gain ICCBF baseline on the
# tuning bank (separate from the evaluation bank). Every grid point runs on the same cases
# and the same noise stream, all points in one batched rollout.
defaults:
  - config
  - _self_

tune:
  episodes: 50             # cases of the tuning bank
  bank_seed: 777           # the tuning bank's seed (the evaluation bank is eval.bank_seed)
  theta: null              # per level of the hierarchy, the candidate gains (shared by every
                           #   barrier); null: [0.1, 0.3, 1.0] x (N_j + 1) in the task's range
  cv: null                 # candidate CLF gains; null: [0.1, 0.3, 1.0] where the task has a CLF
  rule: null               # fuel | completion: least fuel among fully safe points with no QP
                           #   failure; "completion" ranks them by completion first. null: the
                           #   task's tune_rule (fuel unless the task says otherwise)
  max_envs: 4096           # grid points x cases per batched rollout (chunks beyond that)
output_dir: ${hydra:runtime.output_dir}
progress: true

hydra:
  run:
    dir: outputs/tune/${task.name}
