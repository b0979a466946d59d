# MADDPG-CBF (paper: Drones 2024, 8(9), 481) on MultiDroneEnv. Every value can be overridden
# on the command line, e.g. `python recipes/maddpg_cbf.py algorithm=iddpg safety=none seed=3`.
defaults:                # env.*, shield.*, model.*: the library's own defaults (safe_torchrl/training/config.py)
  - env: library
  - shield: library
  - model: library
  - _self_

seed: 0
algorithm: maddpg        # maddpg (centralised critic) | iddpg (decentralised critic)
safety: hocbf            # hocbf (differentiable layer in the actor) | filter (shield in the env, gradient stops) | none
intervention_penalty: 0.0  # safety=filter only: the training reward pays λ·‖u_safe − u‖²/u_max² per drone and step
device: cpu
resume: false            # continue the run in hydra.run.dir from checkpoints/last.pt; auto: if it exists
threads: 2               # torch intra-op threads

# env.*    any DroneScenario field (safe_torchrl/envs/scenario.py), e.g. env.dim=3 env.init=unsafe;
#          env.num_envs: parallel scenes in the batched env (32)
# shield.* any HOCBFSafetyLayer keyword (safe_torchrl/safety/layer.py), e.g. shield.poles=[0.3,0.3]
# model.*  hidden (256 x 128), share_params, route_assist (null: the learned actor alone; [15, 60] degrees: the
#          route follower takes over as the route turns),
#          action (velocity: a setpoint; acceleration: the paper's), encoder, target_hold
# docs/defaults.md gives every value and why; +experiment=paper is the paper's own form.

collector:
  frames_per_batch: 3200 # one episode per env per batch: num_envs * max_steps
  total_frames: 480000   # 150 batches, 11–23 min alone on 2 threads by the day (docs/defaults.md)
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
  gamma: 0.95            # paper
  tau: 0.01              # paper
  imitation: 0.4         # λ: the actor loss adds λ·|Q|·(its error to the route follower's action where the route
                         # turns, safe_torchrl/imitation.py); 0: DDPG's loss alone. The actor flies alone (model.route_assist null)
  imitation_blend: [15.0, 60.0]  # (θ0, θ1) degrees: imitation's weight rises from 0 at θ0 to 1 at θ1

exploration:
  sigma_init: 1.0        # noise std in units of u_max, on the nominal action
  sigma_end: 0.05
  anneal_fraction: 0.7   # of the run

eval:
  episodes: 100
  interval: 50           # iterations between evaluations (and at the end)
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
  callbacks:
    recipe_check:        # unknown +keys and a bad resume are refused before the run directory is written
      _target_: safe_torchrl.training.RecipeCheck
