# @package _global_
# Beyond the paper: a city. 3 drones among 9 buildings (axis-aligned boxes, the same in every scene) in a
# 4 km square, no disc obstacles; starts and targets are drawn in the streets, each target reachable from
# its drone's start. Streets are 0.9 km wide, room for two drones to pass (2·δ_b + δ_t = 0.55 km); the
# avenue between the two eastern columns is 0.36 km: open to one drone (it needs 2·δ_b = 0.3 km) under
# the shield's exact boxes, closed under their circumscribed circles.
# Episodes grow with the world and the detours (180 steps = 90 s). docs/scenes.md.
#   python recipes/maddpg_cbf.py +experiment=city
#   python recipes/summarize.py sweep_dir=runs/city out_dir=results/city ship_as=policy.pt
#   python benchmarks/bench_baseline.py --checkpoint results/city/policy.pt --seed 2000   # beside the route follower
resume: auto
env:
  n_drones: 3
  n_obstacles: 0
  world_size: 4.0
  max_steps: 180
  route_planner: local    # as results/city was trained (the default became the graph route after it)
  buildings:              # (x_low, y_low, x_high, y_high), km: a 3 × 3 grid of blocks
    - [0.40, 0.40, 0.90, 0.90]
    - [1.80, 0.40, 2.30, 0.90]
    - [2.66, 0.40, 3.20, 0.90]   # 0.36 km east of its neighbour: the narrow avenue, in every row
    - [0.40, 1.80, 0.90, 2.30]
    - [1.80, 1.80, 2.30, 2.30]
    - [2.66, 1.80, 3.20, 2.30]
    - [0.40, 3.20, 0.90, 3.60]
    - [1.80, 3.20, 2.30, 3.60]
    - [2.66, 3.20, 3.20, 3.60]
collector:
  frames_per_batch: 5760  # one episode per scene per batch: 32 × 180
  total_frames: 864000    # 150 batches
logger:
  group: city
hydra:
  run:
    dir: runs/city/${algorithm}_${safety}_${env.init}_s${seed}
