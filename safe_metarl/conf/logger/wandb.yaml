# wandb runs offline by default (no internet here); `logger.mode=online` to sync.
defaults:
  - /schema/logger@_here_
  - _self_

backend: wandb
