# @package _global_
# Beyond the paper: the default scene in 3-D (3 drones, 2 spherical obstacles), MADDPG-CBF, on
# the first defaults. The scene itself is scene_3d_default.yaml's.
#   python recipes/maddpg_cbf.py +experiment=scene_3d
#   python recipes/summarize.py sweep_dir=runs/scene_3d prefix=3d_
defaults:
  - first_defaults          # the defaults these results were produced with (first_defaults.yaml)
  - scene_3d_default        # the scene
  - _self_

threads: 1
logger:
  group: scene_3d
hydra:
  run:
    dir: runs/scene_3d/${algorithm}_${safety}_${env.init}_s${seed}
