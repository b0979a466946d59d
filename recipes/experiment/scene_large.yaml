# @package _global_
# Beyond the paper: a larger 2-D scene (6 drones, 4 obstacles in a 3 km square), MADDPG-CBF with
# the size-agnostic swarm encoder (model.encoder=swarm: one SwarmEncoder network for every drone,
# an attention critic), so the trained policy flies swarms of any size (docs/scenes.md). The world
# grows with the swarm so the scene is not just crowded; episodes grow with the world so the
# farthest target stays reachable (4.24 km / 0.1 km/s + 10 s < 75 s).
#   python recipes/maddpg_cbf.py +experiment=scene_large
#   python recipes/summarize.py sweep_dir=runs/scene_large out_dir=results/scene_large ship_as=policy.pt
#   python benchmarks/bench_swarm_transfer.py        # the policy at 6, 12, 24 and 48 drones
resume: auto
env:
  n_drones: 6
  n_obstacles: 4
  world_size: 3.0
  max_steps: 150
  route_planner: local           # as results/scene_large was trained (the default became the graph route after it)
model:
  encoder: swarm
  action: velocity               # the network outputs a velocity setpoint (stopping is an output of 0)
                                 # (route imitation, no route assist: the library's defaults)
collector:
  frames_per_batch: 4800         # one episode per scene per batch: 32 × 150
  total_frames: 720000           # 150 batches
optim:
  updates_per_batch: 32          # one network for six drones: each update sees 6 × 1024 drone-samples
eval:
  interval: 50
logger:
  group: scene_large
hydra:
  run:
    dir: runs/scene_large/${algorithm}_${safety}_${env.init}_s${seed}
