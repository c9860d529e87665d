#!/usr/bin/env bash
# A one-node SLURM on this machine, for tests of the sweep engine's SLURM launcher (docs/sweeps.md).
#
#   tools/slurm_local.sh start [STATE_DIR]    install slurm-wlm and munge with apt-get if missing (and
#                                            say so), start munged, slurmctld and slurmd, wait until
#                                            the node is idle, print `export SLURM_CONF=...`
#   tools/slurm_local.sh stop [STATE_DIR]     cancel every job, stop the daemons
#   tools/slurm_local.sh status [STATE_DIR]   sinfo and squeue
#
# Everything lives in STATE_DIR (default /tmp/slurm_local; $SLURM_LOCAL_PORT, default 6817, and the
# next port are the daemons'): the munge key and socket, slurm.conf,
# the daemons' state, pid and log files (kept after stop, for a failing test to show). The node
# is this machine (its cores and memory), one partition `local`, select/cons_tres, no accounting
# database (submitit reads job states from squeue and sacct; sacct needs slurmdbd, so the tests
# watch squeue), scheduler and timeouts short so that a test is quick. Needs root (the daemons
# run as root, which a one-node test cluster allows). Exit 0; 1 when a daemon does not come up
# (its log's tail is printed); 2 on a bad command.
set -euo pipefail

cmd=${1:-}
STATE=${2:-${SLURM_LOCAL_DIR:-/tmp/slurm_local}}
CONF=$STATE/slurm.conf
PORT=${SLURM_LOCAL_PORT:-6817}  # slurmctld's; slurmd's is the next one
export SLURM_CONF=$CONF

need_packages() {
    local missing=()
    command -v slurmctld >/dev/null || missing+=(slurm-wlm)
    command -v munged >/dev/null || missing+=(munge)
    if [ ${#missing[@]} -gt 0 ]; then
        echo "slurm_local: installing ${missing[*]} with apt-get" >&2
        apt-get update -qq >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >&2
    fi
}

write_conf() {
    local host cpus mem
    host=$(hostname -s)
    cpus=$(nproc)
    mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))  # MB, 1 GB left to the system
    mkdir -p "$STATE/ctld" "$STATE/d" "$STATE/log"
    cat > "$CONF" <<EOF
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
SlurmctldPort=$PORT
SlurmdPort=$(( PORT + 1 ))
AuthType=auth/munge
AuthInfo=socket=$STATE/munge.socket
CredType=cred/munge
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2,bf_interval=2
MessageTimeout=10
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=30
KillWait=10
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
DefMemPerCPU=$(( mem / cpus ))
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

log_tail() {
    echo "slurm_local: $1 did not come up; the tail of $2:" >&2
    tail -n 20 "$2" >&2 || true
    exit 1
}

running() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

start() {
    [ "$(id -u)" = 0 ] || { echo "slurm_local: needs root (the daemons run as root)" >&2; exit 2; }
    need_packages
    mkdir -p "$STATE"
    write_conf
    if ! running "$STATE/munged.pid"; then
        [ -f "$STATE/munge.key" ] || mungekey --create --keyfile="$STATE/munge.key" --force
        chmod 600 "$STATE/munge.key"
        munged --force --key-file="$STATE/munge.key" --socket="$STATE/munge.socket" \
            --pid-file="$STATE/munged.pid" --log-file="$STATE/log/munged.log" --seed-file="$STATE/munge.seed" \
            || log_tail munged "$STATE/log/munged.log"
    fi
    running "$STATE/slurmctld.pid" || slurmctld -f "$CONF" || log_tail slurmctld "$STATE/log/slurmctld.log"
    running "$STATE/slurmd.pid" || slurmd -f "$CONF" || log_tail slurmd "$STATE/log/slurmd.log"
    for _ in $(seq 60); do
        if sinfo -h -N -o %t 2>/dev/null | grep -qx idle; then
            echo "export SLURM_CONF=$CONF"
            return 0
        fi
        sleep 1
    done
    sinfo -N >&2 || true
    log_tail "the node (not idle after 60 s)" "$STATE/log/slurmd.log"
}

stop() {
    if running "$STATE/slurmctld.pid"; then
        scancel --full --quiet --user=root 2>/dev/null || true
        sleep 1
    fi
    for daemon in slurmd slurmctld munged; do
        if running "$STATE/$daemon.pid"; then
            kill "$(cat "$STATE/$daemon.pid")" || true
            for _ in $(seq 20); do running "$STATE/$daemon.pid" || break; sleep 0.5; done
        fi
    done
    echo "slurm_local: stopped (state and logs kept in $STATE)"
}

case "$cmd" in
    start) start ;;
    stop) stop ;;
    status) sinfo; squeue ;;
    *) echo "usage: tools/slurm_local.sh start|stop|status [STATE_DIR]" >&2; exit 2 ;;
esac
