# The ICCBF-QP safety filter.
defaults:
  - /schema/filter@_here_
  - _self_

