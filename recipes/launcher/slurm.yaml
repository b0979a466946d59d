# @package _global_
# Run a sweep on SLURM through hydra's submitit launcher (pip install -e ".[cluster]"):
#   python recipes/maddpg_cbf.py +experiment=paper_sweep launcher=slurm hydra.launcher.partition=cpu
# Every job is one training run in its own hydra.sweep.dir/subdir (on a shared filesystem), with
# its own seed and the sweep's wandb group; resume=auto lets a requeued job continue in place.
# Give each run more cores with threads=N and hydra.launcher.cpus_per_task=N.
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    timeout_min: 120
    cpus_per_task: 2
    mem_gb: 8
    tasks_per_node: 1
    nodes: 1
    partition: null
    array_parallelism: 36
    max_num_timeout: 3      # requeue on timeout; resume=auto continues from the checkpoint
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
