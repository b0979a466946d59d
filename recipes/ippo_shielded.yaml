# IPPO / MAPPO on MultiDroneEnv, the HOCBF shield appended to the env as a TorchRL transform.
#   python recipes/ippo_shielded.py                 # shielded IPPO
#   python recipes/ippo_shielded.py shield=false    # the same PPO without the shield
seed: 0
shield: true             # append HOCBFSafetyTransform to the env (the only safety-specific line)
centralised_critic: false  # false: IPPO, true: MAPPO
device: cpu
threads: 2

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
  observation: extended  # paper | extended (adds obstacle offsets and teammate velocities)
  num_envs: 64           # parallel scenes in the batched env

shield_kwargs:           # HOCBFSafetyTransform.from_scenario keywords
  poles: [0.2, 0.2]
  team_mode: velocity

model:
  hidden: [128, 128]
  share_params: true

collector:
  frames_per_batch: 6400 # one episode per env per batch
  total_frames: 1280000

ppo:
  epochs: 4
  minibatch_size: 1600
  lr: 3.0e-4
  max_grad_norm: 1.0
  clip_epsilon: 0.2
  entropy_coef: 1.0e-3
  gamma: 0.99
  lmbda: 0.95

eval:
  episodes: 100
  interval: 20
  seed: 1000

logger:
  backend: wandb         # wandb (offline) | csv ; a CSV log is always written too
  project: safe_torchrl
  group: null

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_ippo_shield-${shield}_s${seed}
  job:
    chdir: false
