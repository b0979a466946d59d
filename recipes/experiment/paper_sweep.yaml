# @package _global_
# The paper's comparison (§5.2): {MADDPG, IDDPG} × {CBF layer, CBF filter, no shield} × {SI, UI}
# × 3 seeds, two runs at a time on hydra's joblib launcher. Interrupt it at will: running it
# again resumes every unfinished run from its checkpoint and skips the finished ones.
#
#   python recipes/maddpg_cbf.py +experiment=paper_sweep
#   python recipes/summarize.py                 # results/summary.json, results/*.png
#
# On a SLURM cluster: add `launcher=slurm` (recipes/launcher/slurm.yaml).
defaults:
  - /launcher: local        # joblib, 2 jobs (recipes/launcher/local.yaml)
  - first_defaults          # the defaults these results were produced with (first_defaults.yaml)
  - _self_

resume: auto
threads: 1                       # one core per run, two runs side by side
collector:
  total_frames: 320000           # per-run budget: 100 iterations of 3200 frames
eval:
  interval: 20
logger:
  group: paper_sweep
checkpoint:
  interval: 5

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
