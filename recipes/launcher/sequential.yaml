# @package _global_
# Sweep jobs one after the other in this process (hydra's basic launcher).
defaults:
  - override /hydra/launcher: basic
