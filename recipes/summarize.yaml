# Summarise a sweep: python recipes/summarize.py [sweep_dir=runs/paper_sweep] [out_dir=results/paper_sweep]
sweep_dir: runs/paper_sweep
out_dir: results/paper_sweep
episodes: 8              # test episodes recorded per shipped policy for the trajectory figures
episode: 0               # which of them is drawn (the same scene for every algorithm)
eval_seed: 1000          # the training runs' evaluation seed: the recorded scenes are test scenes
ship_seeds: [0]          # copy these seeds' small policies to ${out_dir}/policies/<alg>_<init>_seed<s>.pt
ship_as: null            # a one-run experiment (scene_3d, scene_large): policy.pt ships its policy as ${out_dir}/policy.pt
inits: [safe, unsafe]    # summarise the runs of these initialisations (one half of a sweep: [unsafe])
hydra:
  run:
    dir: outputs/summarize/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
