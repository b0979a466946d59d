# @package _global_
# Sweep jobs side by side on this machine through hydra's joblib launcher.
defaults:
  - override /hydra/launcher: joblib

hydra:
  launcher:
    n_jobs: 2               # one core per run on a 2-core machine (threads: 1)
