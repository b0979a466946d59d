# @package _global_
# The paper's comparison (§5.2) on the recipe's defaults (route observation and frame, route
# assist, 256 x 128, poles 0.4 with the escape): {MADDPG, IDDPG} × {CBF layer, CBF filter,
# no shield} × {SI, UI} × 3 seeds, two runs at a time. Interrupt it at will: running it again
# resumes every unfinished run from its checkpoint and skips the finished ones.
#
#   python recipes/maddpg_cbf.py +experiment=paper_sweep
#   python recipes/summarize.py                    # -> results/paper_sweep/ (docs/paper_reproduction.md)
#   (one half: env.init=unsafe when training, inits=[unsafe] when summarising)
#
# Every variant's actor has the route assist in front of it (with safety=none too: the assist
# steers, it does not shield), so the comparison isolates the shield.
defaults:
  - /launcher: local        # joblib, 2 jobs (recipes/launcher/local.yaml)
  - _self_

resume: auto
threads: 1                       # one core per run, two runs side by side
env:
  route_planner: local           # the route the sweep was measured with (the default became the graph route after it)
model:
  action: acceleration           # the network outputs the acceleration, as the sweep was measured (the default
                                 # became velocity setpoints after it: docs/paper_reproduction.md, "How it ran")
  route_assist: [15.0, 60.0]     # and behind the route assist, without imitation (the default after it)
optim:
  imitation: 0.0
collector:
  total_frames: 480000           # per-run budget, the default's: 150 iterations (8–28 min a run two at a time here, with the machine's load)
eval:
  interval: 25
logger:
  group: paper_sweep
checkpoint:
  interval: 10

hydra:
  mode: MULTIRUN
  sweep:
    dir: runs/paper_sweep
    subdir: ${algorithm}_${safety}_${env.init}_s${seed}
  sweeper:
    params:                      # first listed varies slowest: SI seed 0's comparison comes first
      env.init: safe,unsafe
      seed: 0,1,2
      safety: hocbf,none,filter
      algorithm: maddpg,iddpg
