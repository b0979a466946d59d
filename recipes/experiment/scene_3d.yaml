# @package _global_
# Beyond the paper: the default scene in 3-D (3 drones, 2 spherical obstacles in a 2 km cube),
# MADDPG-CBF on the recipe's defaults (docs/scenes.md).
#   python recipes/maddpg_cbf.py +experiment=scene_3d
#   python recipes/summarize.py sweep_dir=runs/scene_3d out_dir=results/scene_3d ship_as=policy.pt
resume: auto
env:
  dim: 3
model:
  action: acceleration   # as results/scene_3d was trained (the default became velocity setpoints after it)
  route_assist: [15.0, 60.0]  # as trained (the default became imitation without the assist after it)
optim:
  imitation: 0.0
collector:
  total_frames: 960000   # at the default 480k this scene did not learn (0.00; docs/experiment_log.md)
logger:
  group: scene_3d
hydra:
  run:
    dir: runs/scene_3d/${algorithm}_${safety}_${env.init}_s${seed}
