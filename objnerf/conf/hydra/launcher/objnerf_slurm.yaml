# Sweep a stage on SLURM with Hydra's submitit launcher, without Snakemake:
#   python -m objnerf.train -m hydra/launcher=objnerf_slurm train.depth=true,false ...
defaults:
  - submitit_slurm
partition: gpu
timeout_min: 120
cpus_per_task: 4
gpus_per_node: 1
mem_gb: 16
