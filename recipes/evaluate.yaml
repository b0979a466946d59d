# Evaluate a saved policy: python recipes/evaluate.py checkpoint=PATH episodes=100 seed=1000
checkpoint: ???          # checkpoints/policy.pt (or last.pt) written by recipes/maddpg_cbf.py or ippo_shielded.py
episodes: 100
seed: 1000
device: cpu
target_hold: as_trained  # as_trained | null | [r_in, r_out] target tolerances: a smooth hold at the target
route_assist: as_trained # as_trained | null (the learned actor alone) | [θ0, θ1]: the route assist to evaluate with
record: false            # also write trajectories.npz (for the figures)
shield: {}               # changes to the trained shield, e.g. +shield.rows=discrete (empty: as trained)
env: {}                  # changes to the trained scene, e.g. ++env.world_size=3.0 ++env.max_steps=150
hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  callbacks:
    recipe_check:        # unknown +keys are refused before the run directory is written
      _target_: safe_torchrl.training.RecipeCheck
      open_keys: [shield, env]   # checked against the saved run
