# @package _global_
# The paper's own form of MADDPG-CBF: its observation (eq. 20-24), 128 x 64 networks, the actor
# acting in the world frame, its continuous-time HOCBF rows with their reciprocal split of each
# teammate pair's condition, its single soft QP (slack on every active step), no route assist and
# no deadlock escape, at the 960k-frame budget it was measured at. Everything else
# (scene, hyper-parameters) is the recipe's default. The baseline every reader asks for:
#   python recipes/maddpg_cbf.py +experiment=paper
#   python recipes/summarize.py sweep_dir=runs/paper out_dir=results/paper
env:
  observation: paper
collector:
  total_frames: 960000   # the budget results/paper was run at (the default was 960k then)
model:
  hidden: [128, 64]
  route_assist: null
  action: acceleration   # the paper's: the network outputs the acceleration
shield:
  rows: continuous
  team_mode: reciprocal
  slack_mode: soft
  escape_distance: null
optim:
  imitation: 0.0         # the paper's losses only
logger:
  group: paper
hydra:
  run:
    dir: runs/paper/${algorithm}_${safety}_${env.init}_s${seed}
