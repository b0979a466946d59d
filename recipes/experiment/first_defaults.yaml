# @package _global_
# The recipe's first defaults (the paper's 128 x 64 networks, the extended observation, its QP as
# given with poles 0.2), before the heading frame, the escape and poles 0.4 became the defaults.
# The committed results of paper_sweep, scene_3d and scene_large were produced with these, and
# those experiments include this file so that their commands still reproduce them.
#   python recipes/maddpg_cbf.py +experiment=first_defaults     # the first default run (0.59)
env:
  observation: extended
shield:
  poles: [0.2, 0.2]
  escape_distance: null
model:
  hidden: [128, 64]
  action_frame: heading     # the route frame needs the route observation (with extended: the world frame)
  route_assist: null        # the assist reads the route from the observation
