# safe_metarl's root config. Groups compose one cell of the algo x backbone x task grid:
#   python -m safe_metarl.train algo=ppo backbone=gru task=cruise
# Every node starts from its schema's defaults (/schema/*: the dataclasses of
# safe_metarl/algos/settings.py, in Hydra's ConfigStore); the files hold only what differs.
defaults:
  - /schema/run@_here_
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

run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/${algo.name}/${backbone.name}/${task.name}/seed${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${algo.name}/${backbone.name}/${task.name}/seed${seed}
  job:
    chdir: false
