# Runs the DAG through the cluster-generic executor on this machine: every job is submitted as
# its own job script, in its own process, with nothing shared but the files it declares.
# snakemake --profile workflow/profiles/local-cluster reproduce_all
executor: cluster-generic
cluster-generic-submit-cmd: "workflow/scripts/local_submit.sh"
jobs: 2
latency-wait: 5
