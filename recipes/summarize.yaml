# Summarise a sweep: python recipes/summarize.py [sweep_dir=runs/paper_sweep] [out_dir=results]
sweep_dir: runs/paper_sweep
out_dir: results
episodes: 8              # test episodes recorded per shipped policy for the trajectory figures
episode: 0               # which of them is drawn (the same scene for every algorithm)
eval_seed: 1000          # the training runs' evaluation seed: the recorded scenes are test scenes
ship_seeds: [0]          # copy these seeds' small policies to ${out_dir}/checkpoints/
ship_prefix: sweep_      # ... as <ship_prefix><prefix><alg>_<init>_seed<s>.pt (the default run's are unprefixed)
inits: [safe, unsafe]    # summarise the runs of these initialisations (one half of a sweep: [unsafe])
prefix: ""               # file prefix for the figures, e.g. "3d_" for a second scene's sweep
hydra:
  run:
    dir: outputs/summarize/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
