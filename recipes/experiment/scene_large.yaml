# @package _global_
# Beyond the paper: a larger 2-D scene (6 drones, 4 obstacles in a 3 km square), MADDPG-CBF, on
# the first defaults. The scene itself is scene_large_default.yaml's.
#   python recipes/maddpg_cbf.py +experiment=scene_large
#   python recipes/summarize.py sweep_dir=runs/scene_large prefix=large_
defaults:
  - first_defaults          # the defaults these results were produced with (first_defaults.yaml)
  - scene_large_default     # the scene
  - _self_

threads: 1
logger:
  group: scene_large
hydra:
  run:
    dir: runs/scene_large/${algorithm}_${safety}_${env.init}_s${seed}
