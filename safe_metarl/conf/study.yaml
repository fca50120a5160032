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
    tasks: [docking, docking_adversarial, inspection]
    seeds: [1, 2]
# Overrides for the cells a rule matches (algos / backbones / tasks; a missing key matches
# every cell), in order, before the command line's. Each is a stated departure or a
# training aid; see docs/results.md ("Docking from a teacher").
rules:
  # docking, both variants, every algorithm: the CLF enforced (a slack weight for SI
  # thrusts), the fixed gains tuned with it (results/tune/docking_s1e6), the goal aids
  - tasks: [docking, docking_adversarial]
    overrides:
      - filter.slack_weight=1e6
      - task.fixed_gains.cv=0.03
      - task.reward.w_goal=10
      - task.reward.w_progress=0.05
  # ... and PPO's start from the hand-written teacher, with the update that keeps it
  - algos: [ppo]
    tasks: [docking, docking_adversarial]
    overrides:
      - algo.entropy_coef=0
      - algo.privileged_critic=true
      - algo.init_scale=0.05
      - algo.lr=3e-5
      - algo.burn_in_state=stored
      - algo.clone.teacher=docking_schedule
      - algo.clone.frames=64000
      - algo.clone.epochs=20
  # PPO on inspection, both variants: a narrower exploration from the fixed gains and no
  # entropy bonus (session 9, 16 stochastic episodes of 150 steps at the start of
  # training: std 0.1 ends 9 in a failed QP, std 0.05 and 0.02 end 1, as the deterministic
  # policy does; with std 0.1 every training episode of the first 117 k frames failed)
  - algos: [ppo]
    tasks: [inspection, inspection_adversarial]
    overrides:
      - algo.init_scale=0.05
      - algo.entropy_coef=0

