# MADDPG-CBF (paper: Drones 2024, 8(9), 481) on MultiDroneEnv. Every value can be overridden
# on the command line, e.g. `python recipes/maddpg_cbf.py algorithm=iddpg safety=none seed=3`.
defaults:
  - _self_

seed: 0
algorithm: maddpg        # maddpg (centralised critic) | iddpg (decentralised critic)
safety: hocbf            # hocbf (differentiable layer in the actor) | filter (shield in the env, gradient stops) | none
device: cpu
resume: false            # continue the run in hydra.run.dir from checkpoints/last.pt; auto: if it exists
threads: 2               # torch intra-op threads

env:                     # any DroneScenario field; see safe_torchrl/envs/scenario.py
  n_drones: 3
  n_obstacles: 2
  dim: 2
  world_size: 2.0
  drone_radius: 0.1
  obstacle_radius: 0.2
  barrier_margin: 0.05
  dt: 0.5
  v_max: 0.1
  u_max: 0.02
  max_steps: 100
  target_tolerance: 0.01
  init: safe             # safe (SI) | unsafe (UI)
  reward_weights: [1.0, 1.0, 1.0, 1.0, 1.0]
  team_bonus: 5.0
  observation: route     # paper | extended (adds obstacle offsets and teammate velocities) | heading (all in each drone's heading frame; the actor acts in it) | route (heading + the direction round the obstacles that block the way)
  num_envs: 32           # parallel scenes in the batched env

shield:                  # HOCBFSafetyLayer arguments
  poles: [0.4, 0.4]      # real poles of the HOCBF (1/s); 0.2 (the first default) made drones crawl near barriers
  slack_weight: 1.0e6
  team_mode: velocity    # velocity (ours) | reciprocal (the paper's split)
  backend: exact         # exact | qpth
  escape_distance: 0.1   # km; null = the paper's QP on the nominal as given; > 0 turns pushes into a barrier along it (layer docstring)
  escape_mode: add       # add (a tangential push equal to the inward one is added) | slide (the inward push is replaced by it)
  escape_merge: false    # true: obstacle pairs whose escape zones overlap escape as one capsule (no pocket between them)
  gradient_leak: 0.0     # λ: the actor's gradient through the QP is J + λI (a drone held at a vertex of its safe set has J = 0); the action itself is unchanged

model:
  hidden: [256, 128]     # paper: 128 x 64 for actor and critic (README: what we tried)
  share_params: false
  action_frame: route    # with a heading-frame observation: heading | route (env.observation=route: axis 1 along the route)
  route_assist: [15, 60] # null | [θ0, θ1] degrees: the nominal action goes over to the route follower as the route turns from the target by θ0..θ1 (safe_torchrl/assist.py)

collector:
  frames_per_batch: 3200 # one episode per env per batch: num_envs * max_steps
  total_frames: 960000
  num_workers: 1         # >1: TorchRL's MultiSyncCollector, env.num_envs split over worker processes
  sync: true             # false (local, num_workers > 1): MultiAsyncCollector, workers keep collecting while the learner updates
  backend: local         # local | ray (TorchRL's RayCollector over num_workers remote collectors)
  ray_address: null      # ray backend: null starts a local Ray instance; "ray://host:10001" joins a cluster

buffer:
  size: 300000
  batch_size: 1024

optim:
  updates_per_batch: 48
  lr_actor: 3.0e-4
  lr_critic: 1.0e-3
  max_grad_norm: 1.0
  intervention_coef: 0.0 # hocbf only: actor-loss penalty on ‖u_safe − u_nom‖²/u_max² (SafeDDPGLoss); 0.3 learnt slower
  saturation_coef: 0.0   # actor-loss penalty on the pre-tanh output ‖a_pre‖² (keeps tanh out of saturation)
  gamma: 0.95            # paper
  tau: 0.01              # paper

exploration:
  sigma_init: 1.0        # noise std in units of u_max, on the nominal action
  sigma_end: 0.05
  anneal_fraction: 0.7   # of the run

eval:
  episodes: 100
  interval: 25           # iterations between evaluations (and at the end)
  seed: 1000

logger:
  backend: wandb         # wandb (offline) | csv ; a CSV log is always written too
  project: safe_torchrl
  group: null

checkpoint:
  interval: 25           # iterations (each writes the replay buffer, ~1 s when full)
  keep: false            # also keep checkpoints/iter_XXXXX.pt at every checkpoint

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algorithm}_${safety}_${env.init}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${algorithm}_${safety}_${env.init}_s${seed}
  job:
    chdir: false
