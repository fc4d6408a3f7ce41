#!/usr/bin/env bash
# Configure and start a single-node Slurm on this machine (munge auth, slurmctld + slurmd), for the sweep
# driver's test. Idempotent. Exit 0: Slurm answers; exit 3 with a reason on stdout: it cannot be had here.
set -u
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  echo "Slurm is not installed (Debian: apt-get install slurm-wlm munge)"; exit 3
fi
[ "$(id -u)" -eq 0 ] || { echo "starting slurmctld/slurmd needs root"; exit 3; }
host="$(hostname -s)"
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge /var/lib/munge /var/log/munge
if [ ! -s /etc/munge/munge.key ]; then
  mkdir -p /etc/munge
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null
chmod 400 /etc/munge/munge.key
pgrep -x munged >/dev/null || runuser -u munge -- munged || { echo "munged did not start"; exit 3; }

# The scheduler runs every second (Slurm's defaults: 60 s for the main loop, 30 s for backfill), so that a requeued
# task the test releases starts at once rather than at the next pass. The node's CPUs are the machine's: `nproc`
# would follow OMP_NUM_THREADS, which the tests set to 1, and run the array's tasks one at a time.
conf="$(cat <<CONF
ClusterName=symrl-test
SlurmctldHost=$host
AuthType=auth/munge
SlurmUser=root
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1,bf_interval=1
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MpiDefault=none
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmdSpoolDir=/var/spool/slurmd
StateSaveLocation=/var/spool/slurmctld
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
NodeName=$host CPUs=$(getconf _NPROCESSORS_ONLN) State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
)"
if [ "$conf" != "$(cat /etc/slurm/slurm.conf 2>/dev/null)" ]; then
  printf '%s\n' "$conf" >/etc/slurm/slurm.conf
  if pgrep -x slurmctld >/dev/null; then  # started with another configuration: restart both daemons on this one
    scontrol shutdown >/dev/null 2>&1
    for _ in $(seq 1 30); do pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null || break; sleep 1; done
  fi
fi
if sinfo -h -o %T 2>/dev/null | grep -q idle; then exit 0; fi
pgrep -x slurmctld >/dev/null || slurmctld || { echo "slurmctld did not start: $(tail -n 3 /var/log/slurm/slurmctld.log)"; exit 3; }
pgrep -x slurmd >/dev/null || slurmd || { echo "slurmd did not start: $(tail -n 3 /var/log/slurm/slurmd.log)"; exit 3; }
for _ in $(seq 1 30); do
  sinfo -h -o %T 2>/dev/null | grep -q idle && exit 0
  scontrol update nodename="$host" state=resume >/dev/null 2>&1
  sleep 1
done
echo "the node did not become idle: $(sinfo 2>&1 | tail -n 2) $(tail -n 3 /var/log/slurm/slurmd.log)"
exit 3
