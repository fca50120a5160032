# Recurrent PPO with burn-in (the paper's Algorithm 1). Defaults from its Experimental Setup.
defaults:
  - /schema/algo/ppo@_here_
  - _self_

name: ppo
