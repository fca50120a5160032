#!/usr/bin/env bash
# A single-node Slurm cluster on this machine (munged + slurmctld + slurmd on localhost),
# for trying `hydra/launcher=slurm` for real. Debian/Ubuntu, run as root.
#
#   tools/slurm_local.sh install   # apt-get install slurm-wlm munge (skipped when present)
#   tools/slurm_local.sh start     # write the config, start the daemons, wait for the node
#   tools/slurm_local.sh status    # sinfo + squeue
#   tools/slurm_local.sh stop      # stop the daemons this script started
#   tools/slurm_local.sh check     # exit 0 when this machine can run it (root + apt or installed)
#
# Everything lives under $SLURM_LOCAL_DIR (default /tmp/slurm_local): slurm.conf, state,
# spool, logs and pid files. `start` points the Slurm commands at it through
# /etc/slurm/slurm.conf (a symlink, replaced only when it is absent or one of ours).
# The config: one node with this machine's CPUs and memory, one default partition
# `local`, SlurmUser=root, ProctrackType=proctrack/linuxproc, TaskPlugin=task/none (no
# cgroups needed, so it also runs in a container), no accounting storage (submitit then
# logs harmless `sacct` warnings).
set -euo pipefail

DIR=${SLURM_LOCAL_DIR:-/tmp/slurm_local}
CONF=$DIR/slurm.conf
HOST=$(hostname -s)

die() { echo "slurm_local: $*" >&2; exit 1; }

have_slurm() { command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; }

cmd_check() {
    [ "$(id -u)" = 0 ] || die "needs root (slurmd and munged run as root here)"
    have_slurm && return 0
    command -v apt-get >/dev/null || die "slurm-wlm is not installed and there is no apt-get to install it"
}

cmd_install() {
    cmd_check
    if have_slurm; then
        echo "slurm_local: slurm-wlm and munge already installed ($(slurmctld -V))"
        return 0
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq slurm-wlm munge >/dev/null
    echo "slurm_local: installed $(slurmctld -V)"
}

write_conf() {
    local cpus mem_mb
    cpus=$(nproc)
    # leave 1 GB to the system; Slurm refuses a node whose RealMemory exceeds what it finds
    mem_mb=$(( $(awk '/MemTotal/ {print int($2 / 1024)}' /proc/meminfo) - 1024 ))
    mkdir -p "$DIR"/state "$DIR"/spool "$DIR"/log
    cat >"$CONF" <<EOF
# written by tools/slurm_local.sh: a single-node cluster on $HOST
ClusterName=local
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
JobRequeue=1
# a requeued or cancelled job gets SIGTERM, then SIGKILL this many seconds later
KillWait=10
MinJobAge=600
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=local Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
    mkdir -p /etc/slurm
    if [ -L /etc/slurm/slurm.conf ] || [ ! -e /etc/slurm/slurm.conf ]; then
        ln -sfn "$CONF" /etc/slurm/slurm.conf
    elif ! cmp -s "$CONF" /etc/slurm/slurm.conf; then
        die "/etc/slurm/slurm.conf exists and is not ours; move it away or set SLURM_CONF=$CONF"
    fi
}

start_munge() {
    if munge -n </dev/null >/dev/null 2>&1; then return 0; fi  # already running
    mkdir -p /run/munge /var/log/munge /var/lib/munge
    [ -s /etc/munge/munge.key ] || { mungekey --create --force 2>/dev/null || \
        dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null; }
    if id munge >/dev/null 2>&1; then
        chown -R munge:munge /etc/munge /run/munge /var/log/munge /var/lib/munge
        chmod 0700 /etc/munge; chmod 0400 /etc/munge/munge.key
        runuser -u munge -- munged
    else
        munged --force
    fi
    for _ in $(seq 50); do munge -n </dev/null >/dev/null 2>&1 && return 0; sleep 0.1; done
    die "munged did not start (see /var/log/munge/munged.log)"
}

cmd_start() {
    cmd_check
    have_slurm || die "slurm-wlm is not installed: run '$0 install' first"
    write_conf
    start_munge
    pgrep -F "$DIR/slurmctld.pid" >/dev/null 2>&1 || slurmctld -f "$CONF"
    pgrep -F "$DIR/slurmd.pid" >/dev/null 2>&1 || slurmd -f "$CONF"
    for _ in $(seq 100); do
        if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
            echo "slurm_local: node $HOST up ($(nproc) CPUs), partition 'local', config $CONF"
            return 0
        fi
        sleep 0.2
    done
    tail -n 20 "$DIR"/log/*.log >&2 || true
    die "the node did not come up within 20 s (logs in $DIR/log)"
}

cmd_stop() {
    scontrol shutdown >/dev/null 2>&1 || true
    for pidfile in "$DIR/slurmd.pid" "$DIR/slurmctld.pid"; do
        if [ -s "$pidfile" ]; then
            pid=$(cat "$pidfile")
            kill "$pid" 2>/dev/null || true
            for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        fi
    done
    echo "slurm_local: stopped (munged left running: other users may share it)"
}

cmd_status() {
    sinfo
    squeue
}

case "${1:-}" in
    install) cmd_install ;;
    start) cmd_start ;;
    stop) cmd_stop ;;
    status) cmd_status ;;
    check) cmd_check ;;
    *) echo "usage: $0 install|start|status|stop|check" >&2; exit 2 ;;
esac
