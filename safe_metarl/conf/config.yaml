# safe_metarl's root config. Groups compose one cell of the algo x backbone x task grid:
#   python -m safe_metarl.train algo=ppo backbone=gru task=cruise
defaults:
  - algo: ppo
  - backbone: gru
  - task: cruise
  - filter: default
  - logger: csv
  - _self_
  # per-task presets (the paper's Experimental Setup), loaded when a file exists for the cell;
  # they may also change this file's keys (e.g. total_frames); the command line still wins:
  # `task=docking backbone.hidden_size=64`
  - optional preset/task: ${task}
  - optional preset/algo_task: ${algo}_${task}
  - optional preset/backbone_task: ${backbone}_${task}
  - experiment: null       # experiment=smoke | ... : committed sweeps (see conf/experiment/)

total_frames: 300_000      # environment steps over all envs
num_envs: 32               # batched environments
seed: 0
device: cpu
threads: 1                 # torch intra-op threads (1 is as fast for these sizes and never stalls; null: torch default)
progress: true             # progress bar in a terminal (not a TTY: a log line every progress_interval_s instead)
progress_interval_s: 30    # least seconds between two progress lines in logs (piped output, Slurm, train.log)
run_dir: ${hydra:runtime.output_dir}
checkpoint_every_frames: 100_000
resume: true               # a re-run of the same job continues from its last checkpoint

eval:
  episodes: 500            # size of the fixed evaluation bank
  bank_seed: 2026          # the bank is the same for every policy
  at_end: true             # evaluate the trained policy on the bank when training ends
  bank_file: null          # a saved bank (.npz) to evaluate on instead of generating one
  save_bank: false         # evaluate: also write the bank used to bank.npz beside eval.json
  compare_fixed: true      # also run the fixed gains on the same cases: paired fuel difference (vs_fixed_*)
  every_frames: 0          # also evaluate every this many frames during training, logged as eval/* (0: off)
  periodic_episodes: 32    # cases in the periodic evaluation's bank (drawn from bank_seed)

hydra:
  run:
    dir: outputs/${algo.name}/${backbone.name}/${task.name}/seed${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${algo.name}/${backbone.name}/${task.name}/seed${seed}
  job:
    chdir: false
