# snakemake --profile workflow/profiles/slurm reproduce_all --config profile=paper
# Every job is one stage command on one node; datasets and runs are shared through the file
# system. Adjust partitions and the account to your cluster.
executor: slurm
jobs: 200
latency-wait: 60
retries: 1
rerun-incomplete: true
default-resources:
  slurm_partition: "cpu"
  slurm_account: "objnerf"
  mem_mb: 4000
  runtime: 60
  cpus_per_task: 2
set-threads:  # each job's tools get exactly these (torch, OpenMP, Cycles, COLMAP)
  render: 8
  poses: 8
  train: 4
set-resources:
  render:
    cpus_per_task: 8
    mem_mb: 8000
    runtime: 240
  poses:
    cpus_per_task: 8
    mem_mb: 8000
    runtime: 60
  masks:
    mem_mb: 4000
    runtime: 60
  train:
    slurm_partition: "gpu"
    slurm_extra: "'--gres=gpu:1'"
    cpus_per_task: 4
    mem_mb: 16000
    runtime: 120
