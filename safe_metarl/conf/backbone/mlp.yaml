# Memoryless baseline: same interface, no recurrent state.
defaults:
  - /schema/backbone@_here_
  - _self_

name: mlp
