# `python -m safe_metarl.evaluate run_dir=DIR` or `... task=cruise policy=fixed`
defaults:
  - /schema/evaluate@_here_
  - config
  - _self_

output_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/eval/${policy}/${task.name}
