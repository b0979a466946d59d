# @package _global_
# Beyond the paper: a city. 3 drones among 9 buildings (axis-aligned boxes, the same in every scene) in a
# 3.4 km square, no disc obstacles; starts and targets are drawn in the streets, each target reachable from
# its drone's start. Streets are 0.7 km wide, room for two drones to pass (2·δ_b + δ_t = 0.55 km); the
# one between the two south-eastern blocks is 0.36 km: open to one drone (it needs 2·δ_b = 0.3 km) under
# the shield's exact boxes, closed under their circumscribed circles.
# Episodes grow with the detours (150 steps = 75 s). docs/scenes.md.
#   python recipes/maddpg_cbf.py +experiment=city
#   python recipes/summarize.py sweep_dir=runs/city out_dir=results/city ship_as=policy.pt
#   python benchmarks/bench_baseline.py --checkpoint results/city/policy.pt --seed 2000   # beside the route follower
resume: auto
env:
  n_drones: 3
  n_obstacles: 0
  world_size: 3.4
  max_steps: 150
  buildings:              # (x_low, y_low, x_high, y_high), km: a 3 × 3 grid of blocks
    - [0.30, 0.30, 0.90, 0.90]
    - [1.60, 0.30, 2.20, 0.90]
    - [2.56, 0.30, 3.10, 0.90]   # 0.36 km from its western neighbour: the narrow street
    - [0.30, 1.60, 0.90, 2.20]
    - [1.60, 1.60, 2.20, 2.20]
    - [2.90, 1.60, 3.10, 2.20]
    - [0.30, 2.90, 0.90, 3.10]
    - [1.60, 2.90, 2.20, 3.10]
    - [2.90, 2.90, 3.10, 3.10]
collector:
  frames_per_batch: 4800  # one episode per scene per batch: 32 × 150
  total_frames: 720000    # 150 batches
logger:
  group: city
hydra:
  run:
    dir: runs/city/${algorithm}_${safety}_${env.init}_s${seed}
