# @package _global_
defaults:
  - inspection
