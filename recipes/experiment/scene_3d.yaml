# @package _global_
# Beyond the paper: the default scene in 3-D (3 drones, 2 spherical obstacles), MADDPG-CBF.
#   python recipes/maddpg_cbf.py +experiment=scene_3d
#   python recipes/summarize.py sweep_dir=runs/scene_3d prefix=3d_
defaults:
  - first_defaults          # the defaults these results were produced with (first_defaults.yaml)
  - _self_

resume: auto
threads: 1
env:
  dim: 3
collector:
  total_frames: 480000
logger:
  group: scene_3d
hydra:
  run:
    dir: runs/scene_3d/${algorithm}_${safety}_${env.init}_s${seed}
