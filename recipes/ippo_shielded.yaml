# IPPO / MAPPO on MultiDroneEnv, the HOCBF shield appended to the env as a TorchRL transform.
#   python recipes/ippo_shielded.py                          # shielded IPPO
#   python recipes/ippo_shielded.py safety=none              # the same PPO without the shield
#   python recipes/ippo_shielded.py centralised_critic=true  # MAPPO
defaults:                # env.* and shield.*: the library's own defaults (safe_torchrl/training/config.py)
  - env: library
  - shield: library
  - _self_

seed: 0
safety: filter           # filter (HOCBFSafetyTransform appended to the env: the only safety-specific line) | none
                         # (hocbf, the DDPG recipe's layer inside the actor, has no PPO counterpart)
intervention_penalty: 0.0  # λ >= 0: the training reward pays λ·‖u_safe − u‖²/u_max² per drone and step (at most
                         # 4·dim·λ); 0: none. The shield's transform's, not shield.*; needs safety=filter
centralised_critic: false  # false: IPPO, true: MAPPO
device: cpu
threads: 2

env:                     # any DroneScenario field (safe_torchrl/envs/scenario.py)
  num_envs: 64           # parallel scenes in the batched env
  route_planner: local   # the route results/shielded_ppo was trained on (the library's default became the graph route after it)
# shield.*: any HOCBFSafetyLayer keyword (safe_torchrl/safety/layer.py), e.g. shield.poles=[0.2,0.2]

model:                   # the network samples its action in the route frame; then, as in the DDPG recipe's actor:
  hidden: [128, 128]
  share_params: true
  action: velocity       # velocity (the sample is a velocity setpoint) | acceleration
  route_assist: [15, 60] # [θ0, θ1] degrees: the route follower takes over as the route turns (null: the network alone)
  target_hold: null      # null | [r_in, r_out] target tolerances: a smooth PD hold at the target
  scale_bounds: [0.05, 1.0]  # the TanhNormal's scale (before the tanh) in [low, high]; null: unbounded softplus

collector:
  frames_per_batch: 6400 # one episode per env per batch
  total_frames: 1280000

ppo:
  epochs: 10             # passes over each batch
  minibatch_size: 800
  lr: 3.0e-4
  max_grad_norm: 1.0
  clip_epsilon: 0.2
  entropy_coef: 1.0e-3
  normalize_advantage: true  # each minibatch's advantages to zero mean, unit variance (false: raw GAE)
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
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${ppo_algorithm:${centralised_critic}}_${safety}_s${seed}
  job:
    chdir: false
  callbacks:
    recipe_check:        # unknown +keys are refused before the run directory is written (renamed options
                         # such as shield=false before hydra parses them: ippo_shielded.py)
      _target_: safe_torchrl.training.RecipeCheck
