defaults:
  - /schema/logger@_here_
  - _self_

backend: tensorboard
