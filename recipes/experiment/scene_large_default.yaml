# @package _global_
# Beyond the paper on the recipe's current defaults (route observation and frame, route assist,
# 256 x 128, poles 0.4 with the escape): a larger 2-D scene (6 drones, 4 obstacles in a 3 km
# square), MADDPG-CBF. The world grows with the swarm so the scene is not just crowded; episodes
# grow with the world so the farthest target stays reachable (4.24 km / 0.1 km/s + 10 s < 75 s).
# scene_large.yaml is the same scene on the first defaults (it includes this file).
#   python recipes/maddpg_cbf.py +experiment=scene_large_default
#   python recipes/summarize.py sweep_dir=runs/scene_large_default prefix=large_default_
resume: auto
env:
  n_drones: 6
  n_obstacles: 4
  world_size: 3.0
  max_steps: 150
collector:
  frames_per_batch: 4800         # one episode per scene per batch: 32 × 150
  total_frames: 480000
logger:
  group: scene_large_default
hydra:
  run:
    dir: runs/scene_large_default/${algorithm}_${safety}_${env.init}_s${seed}
