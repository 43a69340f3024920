#!/usr/bin/env bash
# A stand-in for a batch scheduler's submit command: start the job script in the background,
# detached from Snakemake, and print its "job id" (the pid).
set -euo pipefail
jobscript="${@: -1}"
mkdir -p .snakemake/local-cluster
nohup bash "$jobscript" > ".snakemake/local-cluster/$(basename "$jobscript").out" 2>&1 &
echo "$!"
