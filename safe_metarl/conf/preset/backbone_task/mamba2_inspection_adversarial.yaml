# @package _global_
defaults:
  - mamba2_inspection
