#!/usr/bin/env bash
# A private single-node Slurm on this machine (munged, slurmctld, slurmd from Debian's packages
# slurm-wlm and munge), all state in DIR, for trying deploy/slurm/train.sbatch and for its test.
#
#   deploy/slurm/local-cluster.sh start DIR   # prints the SLURM_CONF to export
#   deploy/slurm/local-cluster.sh stop DIR    # stops the three daemons, leaves DIR
#
# Needs root (slurmd starts jobs as their user). Ports: UBRL_SLURM_PORT (6817) and the next one.
set -euo pipefail
CMD=${1:-}; DIR=${2:-}
[[ -n $CMD && -n $DIR ]] || { sed -n '2,8p' "$0"; exit 2; }
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)

stop() {
  for d in slurmd slurmctld munged; do
    if [[ -s $DIR/$d.pid ]]; then
      local p; p=$(cat "$DIR/$d.pid")
      kill -TERM "$p" 2>/dev/null || true
      for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
      kill -KILL "$p" 2>/dev/null || true
      rm -f "$DIR/$d.pid"
    fi
  done
}

case $CMD in
  stop) stop; exit 0 ;;
  start) ;;
  *) echo "local-cluster.sh: unknown command $CMD (start or stop)" >&2; exit 2 ;;
esac
for b in munged slurmctld slurmd sbatch; do
  command -v "$b" >/dev/null || { echo "local-cluster.sh: $b is not installed (apt-get install slurm-wlm munge)" >&2; exit 1; }
done
PORT=${UBRL_SLURM_PORT:-6817}
HOST=$(hostname -s)
CPUS=$(nproc)
MEM=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 / 2 ))
mkdir -p "$DIR/state" "$DIR/spool" "$DIR/munge"
chmod 700 "$DIR/munge"
[[ -s $DIR/munge/munge.key ]] || { dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none; chmod 400 "$DIR/munge/munge.key"; }
cat >"$DIR/slurm.conf" <<CONF
ClusterName=ubrl-local
SlurmctldHost=$HOST
SlurmctldPort=$PORT
SlurmdPort=$(( PORT + 1 ))
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
# A requeued job may start again once its old credential expires (default 120 s, then the
# requeue waits as long); 10 s keeps a preempt-and-resume cycle short.
AuthInfo=socket=$DIR/munge/munge.socket,cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
SlurmdTimeout=30
InactiveLimit=0
KillWait=30
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
CONF
echo "CgroupMountpoint=/sys/fs/cgroup" >"$DIR/cgroup.conf"  # unused (task/none), but slurmd reads it
export SLURM_CONF=$DIR/slurm.conf
stop
munged --force --socket="$DIR/munge/munge.socket" --key-file="$DIR/munge/munge.key" \
  --pid-file="$DIR/munged.pid" --log-file="$DIR/munged.log" --seed-file="$DIR/munge/seed"
slurmctld -i
slurmd
for _ in $(seq 100); do
  if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    echo "export SLURM_CONF=$SLURM_CONF"
    exit 0
  fi
  sleep 0.2
done
echo "local-cluster.sh: the node did not come up; logs in $DIR:" >&2
tail -n 5 "$DIR"/*.log >&2 || true
stop
exit 1
