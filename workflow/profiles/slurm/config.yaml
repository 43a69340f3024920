# snakemake --profile workflow/profiles/slurm reproduce_all --config profile=paper
# Every job is one stage command on one node; datasets and runs are shared through the file
# system. Adjust partitions and the account to your cluster. Training runs on CPU nodes: the
# CUDA path has not been measured (docs/cluster.md says how to send it to GPU nodes). Job states
# come from sacct where the cluster keeps accounting; without it pass --slurm-status-command squeue.
executor: slurm
jobs: 200
latency-wait: 60
retries: 1
rerun-incomplete: true
default-resources:
  slurm_partition: "cpu"
  slurm_account: "objnerf"
# Each rule's mem_mb, runtime and cpus_per_task (and its threads) are the ones measured for the
# profile that runs (objnerf/conf/resources.yaml, made from benchmark files by
# `python -m objnerf.job_resources`); a retry asks for `attempt` times the memory.
