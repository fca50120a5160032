# @package _global_
defaults:
  - docking
