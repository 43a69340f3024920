#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for the tests of the SLURM profile (docs/cluster.md):
#   workflow/slurm/local-cluster.sh up     install (Debian's slurmctld, slurmd, munge), configure, start
#   workflow/slurm/local-cluster.sh down   stop the daemons
# `make slurm` and `make slurm-down` run it. Needs root. The node has this machine's cores and its
# memory less 1 GB; partitions `cpu` (the default) and `gpu` (the same node, no GPU: for dry runs).
# No accounting daemon (slurmdbd): job states come from squeue (--slurm-status-command squeue).
set -euo pipefail
CONF=/etc/slurm/slurm.conf
HOST=$(hostname -s)

up() {
  if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurmctld slurmd slurm-client munge >/dev/null
  fi
  local cpus memory
  cpus=$(nproc)
  memory=$(( $(awk '/MemTotal/ {print int($2 / 1024)}' /proc/meminfo) - 1024 ))
  mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge /var/lib/munge /var/log/munge
  cat > "$CONF" <<CONF
# written by workflow/slurm/local-cluster.sh: one node, this machine
ClusterName=objnerf-local
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
# memory is enforced by polling each job's resident memory (no cgroups in a container)
JobAcctGatherType=jobacct_gather/linux
JobAcctGatherFrequency=task=1
JobAcctGatherParams=OverMemoryKill
MpiDefault=none
KillWait=5
MinJobAge=600
NodeName=$HOST CPUs=$cpus RealMemory=$memory State=UNKNOWN
PartitionName=cpu Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
PartitionName=gpu Nodes=$HOST MaxTime=INFINITE State=UP
CONF
  if [ ! -s /etc/munge/munge.key ]; then
    mkdir -p /etc/munge
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 2>/dev/null
    chmod 400 /etc/munge/munge.key
  fi
  chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
  pgrep -x munged >/dev/null || sudo_munge
  pgrep -x slurmctld >/dev/null || slurmctld
  pgrep -x slurmd >/dev/null || slurmd
  for _ in $(seq 30); do
    if sinfo -h -o %T 2>/dev/null | grep -q idle; then
      echo "local SLURM cluster up: node $HOST, $cpus CPUs, $memory MB; partitions cpu, gpu"
      return 0
    fi
    sleep 1
  done
  echo "local SLURM cluster did not come up: see /var/log/slurm/" >&2
  sinfo >&2 || true
  return 1
}

sudo_munge() {
  if id munge >/dev/null 2>&1; then
    su -s /bin/sh munge -c "munged" 2>/dev/null || munged --force
  else
    munged --force
  fi
}

down() {
  for daemon in slurmd slurmctld munged; do
    pkill -x "$daemon" 2>/dev/null || true
  done
  echo "local SLURM cluster down"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  *) echo "usage: $0 up|down" >&2; exit 2 ;;
esac
