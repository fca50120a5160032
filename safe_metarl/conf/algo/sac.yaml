# Recurrent SAC with burn-in (the paper's Algorithm 2). Defaults from its Experimental Setup.
defaults:
  - /schema/algo/sac@_here_
  - _self_

name: sac
init_scale: 0.3            # initial policy std (pre-tanh)
