# @package _global_
# Beyond the paper on the recipe's current defaults (route observation and frame, route assist,
# 256 x 128, poles 0.4 with the escape): the default scene in 3-D (3 drones, 2 spherical
# obstacles), MADDPG-CBF. scene_3d.yaml is the same scene on the first defaults (it includes
# this file).
#   python recipes/maddpg_cbf.py +experiment=scene_3d_default
#   python recipes/summarize.py sweep_dir=runs/scene_3d_default prefix=3d_default_
resume: auto
env:
  dim: 3
collector:
  total_frames: 480000
logger:
  group: scene_3d_default
hydra:
  run:
    dir: runs/scene_3d_default/${algorithm}_${safety}_${env.init}_s${seed}
