#!/usr/bin/env bash
# Start a throw-away one-node SLURM cluster on this host (slurmctld + slurmd + munge) for the
# cluster-launcher tests, and print its slurm.conf path. Installs Debian's slurm-wlm and munge
# when missing. Prints nothing (and the SLURM tests skip) when no cluster can be had.
# No accounting (slurmdbd): job states come from squeue/scontrol; see shared/reference/slurm.md.
set -uo pipefail
log() { echo "slurm: $*" >&2; }
if [ "$(id -u)" != 0 ]; then log "not root: no cluster"; exit 0; fi
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    log "installing Debian's slurm-wlm and munge"
    apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >&2 \
        || { log "apt-get install slurm-wlm munge failed"; exit 0; }
fi
host=$(hostname -s)
dir=$(mktemp -d /tmp/snnstudy-slurm.XXXXXX)
mkdir -p "$dir/state" "$dir/spool" /etc/munge /var/run/munge /var/lib/munge /var/log/munge /etc/slurm
if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown munge:munge /etc/munge/munge.key /var/run/munge /var/lib/munge /var/log/munge
chmod 400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    munged --force >&2 || { log "munged did not start"; exit 0; }
fi
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 3 / 4 ))
conf=/etc/slurm/slurm.conf
cat > "$conf" <<EOF
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
KillWait=10
MinJobAge=300
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:2
EOF
# a cluster already running from an earlier call: restart it on this configuration
for pidfile in /tmp/snnstudy-slurm.*/slurmd.pid /tmp/snnstudy-slurm.*/slurmctld.pid; do
    [ -s "$pidfile" ] && kill "$(cat "$pidfile")" 2>/dev/null
done
sleep 1
slurmctld >&2 || { log "slurmctld did not start: $(tail -3 "$dir/slurmctld.log" 2>/dev/null)"; exit 0; }
slurmd >&2 || { log "slurmd did not start: $(tail -3 "$dir/slurmd.log" 2>/dev/null)"; exit 0; }
for _ in $(seq 30); do
    if sinfo -h -o %T 2>/dev/null | grep -qE 'idle|mix|alloc'; then
        log "one-node cluster up on $host ($cpus CPUs), logs in $dir"
        echo "$conf"
        exit 0
    fi
    sleep 0.5
done
log "the node did not come up: $(sinfo 2>&1 | tail -2)"
exit 0
