# @package _global_
# Beyond the paper: the default scene in 3-D (3 drones, 2 spherical obstacles), MADDPG-CBF.
#   python recipes/maddpg_cbf.py +experiment=scene_3d
#   python recipes/summarize.py sweep_dir=runs/scene_3d prefix=3d_
resume: auto
threads: 1
env:
  observation: extended          # pinned: the defaults when the results were produced
  dim: 3
collector:
  total_frames: 480000
logger:
  group: scene_3d
hydra:
  run:
    dir: runs/scene_3d/${algorithm}_${safety}_${env.init}_s${seed}
# The recipe's defaults when these results were produced (results/summary.json), pinned so that
# this command still reproduces them after the defaults moved on.
shield:
  poles: [0.2, 0.2]
  escape_distance: null
model:
  hidden: [128, 64]
