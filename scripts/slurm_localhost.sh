#!/usr/bin/env bash
# A one-node Slurm cluster on this machine (Debian's slurmctld, slurmd, munge), for the tests of
# slurm/*.sbatch: `sudo bash scripts/slurm_localhost.sh` installs what is missing, writes a
# slurm.conf for localhost and starts munged, slurmctld and slurmd (no systemd needed).
# Idempotent; `scripts/slurm_localhost.sh stop` stops the daemons, munged too (a munged killed
# from outside leaves its socket behind, and every later MPI start then waits ~2.3 s in PMIx's
# munge retries; TERM lets it remove the socket). Not for production use.
set -euo pipefail

stop() {  # TERM, then KILL what is left (a daemon busy with a job may not answer TERM)
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  # pgrep -x takes a pattern of at most 15 characters: one name a call
  for _ in 1 2 3 4 5; do
    pgrep -x slurmd >/dev/null || pgrep -x slurmctld >/dev/null || break
    sleep 1
  done
  for name in slurmd slurmctld slurmstepd; do pkill -9 -x "$name" 2>/dev/null || true; done
}
if [ "${1:-}" = stop ]; then
  stop
  pkill -x munged 2>/dev/null || true
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "slurm_localhost: run as root (it installs packages and starts daemons)" >&2
  exit 2
fi
# libpmix-dev: the libpmix.so link that srun --mpi=pmix loads (Debian's Open MPI speaks PMIx)
DEBS=(slurmctld slurmd slurm-client munge libpmix-dev)
missing=()
for p in "${DEBS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  stop  # daemons started before a package arrived (e.g. libpmix-dev) must restart
fi

# The node as slurmd itself sees the hardware (`slurmd -C`). Not `nproc`: it honours
# OMP_NUM_THREADS (the Makefile sets 1), and a node declared with 1 CPU leaves a 2-task job
# pending for ever.
hardware=$(/usr/sbin/slurmd -C | head -n 1)
field() { sed -n "s/.*\b$1=\([0-9]*\).*/\1/p" <<<"$hardware"; }
mem=$(( $(field RealMemory) - 1024 ))
node="CPUs=$(field CPUs) Boards=$(field Boards) SocketsPerBoard=$(field SocketsPerBoard)"
node="$node CoresPerSocket=$(field CoresPerSocket) ThreadsPerCore=$(field ThreadsPerCore)"
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge
conf=$(cat <<CONF
# written by hybrid_mp's scripts/slurm_localhost.sh: one node, this machine
ClusterName=localhost
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=pmix
ReturnToService=2
# a job at its time limit gets its --signal, then KillWait seconds after SIGTERM before SIGKILL
KillWait=30
MinJobAge=600
NodeName=localhost $node RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
)
if [ "$(cat /etc/slurm/slurm.conf 2>/dev/null)" != "$conf" ]; then
  stop  # daemons running with another configuration must read this one
  printf '%s\n' "$conf" > /etc/slurm/slurm.conf
fi

if [ ! -s /etc/munge/munge.key ]; then
  mkdir -p /etc/munge
  dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
chmod 0400 /etc/munge/munge.key
pgrep -x munged >/dev/null || runuser -u munge -- /usr/sbin/munged
pgrep -x slurmctld >/dev/null || /usr/sbin/slurmctld
pgrep -x slurmd >/dev/null || /usr/sbin/slurmd
for _ in $(seq 1 30); do
  if sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    echo "slurm_localhost: up ($(sinfo -h -o '%P %D %c %T'))"
    exit 0
  fi
  scontrol update nodename=localhost state=resume >/dev/null 2>&1 || true
  sleep 1
done
echo "slurm_localhost: the node did not come up; see /var/log/slurm/" >&2
sinfo >&2 || true
exit 1
