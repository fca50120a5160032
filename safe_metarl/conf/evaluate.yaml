# `python -m safe_metarl.evaluate run_dir=DIR` or `... task=cruise policy=fixed`
defaults:
  - config
  - _self_

policy: learned            # learned (needs run_dir=DIR) | fixed (task.fixed_gains, no network)
run_dir_in: null           # set by `run_dir=DIR` on the command line
save_trajectories: false   # also write trajectories.npz beside eval.json (for the report's figures)
output_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/eval/${policy}/${task.name}
