#!/usr/bin/env bash
# A one-node Slurm cluster on localhost, run as root from a single state directory, for ilc-sweep's tests.
#
#   tests/slurm/cluster.sh start   install (if missing) and start munged, slurmctld, slurmd; wait until idle
#   tests/slurm/cluster.sh stop    cancel our jobs, stop the daemons this script started (by verified PID)
#   tests/slurm/cluster.sh env     print `export SLURM_CONF=...` for the clients: eval "$(cluster.sh env)"
#   tests/slurm/cluster.sh status  print what runs and whether the node is idle
#
# Environment: ILC_SLURM_STATE  state directory (default /tmp/ilc-slurm; keep it short: the munge socket
#                               path must fit in a unix socket address, 108 bytes)
#              ILC_SLURM_PORT   slurmctld port (default 6817); slurmd uses ILC_SLURM_PORT+1
#              ILC_SLURM_MAX_ARRAY_SIZE  MaxArraySize to configure (default 1001, Slurm's own default)
#
# Callers must stop the cluster in a trap, so a failing test leaves nothing running:
#     bash tests/slurm/cluster.sh start
#     trap 'bash tests/slurm/cluster.sh stop' EXIT
#     eval "$(bash tests/slurm/cluster.sh env)"
#
# Facts this script relies on (found on Debian 12, Slurm 22.05, munge 0.5.15, in a VM whose PID 1 is not an
# init system; see issue 7):
# - Everything runs as root from one state directory: config, spool, state, logs, pid records, munge key and
#   socket. SLURM_CONF points the clients (sbatch, squeue, scontrol, sinfo, scancel) at the config; the
#   daemons get it with -f. Nothing under /etc is read or written.
# - `apt-get install -y --no-install-recommends slurmctld slurmd slurm-client munge` installs everything;
#   Debian's policy-rc.d here keeps the packages' services from starting. `apt-get update` runs first (a fresh
#   machine may have no package lists).
# - munged refuses a socket directory without execute permission for all: the munge dir is 0755, the key
#   0600. Slurm finds the socket through `AuthInfo=socket=...` (used by auth/munge and cred/munge alike).
# - `NodeName=localhost NodeAddr=127.0.0.1` plus `slurmd -N localhost` make the config independent of the
#   machine's hostname. CPUs and RealMemory come from `slurmd -C` (a configured value above the real one
#   drains the node).
# - ProctrackType=proctrack/linuxproc and TaskPlugin=task/none (no cgroup setup needed); accounting,
#   job accounting gathering and job completion logging are off.
# - Array tasks start in waves 3 s apart unless SchedulerParameters=batch_sched_delay=0 (set here), and
#   `sbatch --wait` polls slowly (about 10 s for short jobs): callers poll `squeue` instead (see wait_jobs
#   in smoke.sh).
# - The daemons run in the foreground (munged -F, slurmctld -D, slurmd -D) started by this script, so `$!` is
#   the daemon's PID. Each is recorded as "PID STARTTIME EXE" (STARTTIME is field 22 of /proc/PID/stat); stop
#   signals a PID only while /proc/PID/stat still shows that start time and /proc/PID/exe that binary, since
#   PIDs are reused quickly.
# - Without systemd the exited daemons linger as zombies until PID 1 reaps them: `kill -0` still succeeds on
#   a zombie, so "stopped" means gone from /proc or state Z in /proc/PID/stat.
# - Jobs keep running when slurmd stops, so stop cancels this cluster's jobs first and waits for the queue to
#   empty before stopping slurmd, slurmctld and munged, in that order. If the controller died first, stop
#   SIGKILLs what is left: slurmstepd processes holding this cluster's slurmd.log open (slurmstepd overwrites
#   its environment with its title, so only open files identify it) and job processes whose environment has
#   this cluster's SLURM_CONF and a SLURM_JOB_ID.
# - Accounting is off, so sacct has nothing: a finished task's state and exit code come from
#   `scontrol show job -o ID`, which keeps them for MinJobAge (300 s here; Slurm's default is 300 too).
# - MaxArraySize is configurable (ILC_SLURM_MAX_ARRAY_SIZE): with 4, `sbatch --array=0-4` is refused
#   ("Invalid job array specification"), which smoke.sh uses to prove the split into several arrays.
# - `scancel --batch --signal=USR1 JOB` signals only the batch shells, the same path `--signal=B:USR1@T` takes;
#   with `--time=1 --signal=B:USR1@50` the signal came 13 s after the start (Slurm checks about every 10-30 s,
#   so it may come up to a minute early). A USR1 that arrives before the program has installed its handler
#   kills it (the task ends FAILED with exit 0:10), so a signal handler must be the first thing a task installs.
# Timings on this 2-core VM: install 10 s with fresh package lists (20 s when `apt-get update` has to fetch
# them all), start 0.2-1.9 s (mostly waiting for the node to register as idle), stop about 0.8 s; a 4-task
# array of trivial tasks finishes in about 3 s.
set -euo pipefail

STATE=${ILC_SLURM_STATE:-/tmp/ilc-slurm}
PORT=${ILC_SLURM_PORT:-6817}
MAX_ARRAY_SIZE=${ILC_SLURM_MAX_ARRAY_SIZE:-1001}
MARKER="$STATE/.ilc-slurm-state"
CONF="$STATE/etc/slurm.conf"
SOCKET="$STATE/munge/munge.socket.2"
PACKAGES=(slurmctld slurmd slurm-client munge)
BINARIES=(/usr/sbin/slurmctld /usr/sbin/slurmd /usr/bin/sbatch /usr/bin/squeue /usr/sbin/munged)

log() { printf 'cluster.sh: %s\n' "$*" >&2; }
die() {
  log "error: $*"
  exit 1
}
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# The fields of /proc/PID/stat after the command name (which may hold spaces and parentheses): index 0 is
# field 3 (state), index 19 is field 22 (start time in clock ticks since boot).
proc_fields() {
  local stat
  stat=$(cat "/proc/$1/stat" 2>/dev/null) || return 1
  echo "${stat##*) }"
}

# True while the recorded process still runs (not a zombie) and is the one we started.
is_ours_and_alive() {
  local pid=$1 start=$2 exe=$3 fields state
  fields=$(proc_fields "$pid") || return 1
  read -r -a f <<<"$fields"
  state=${f[0]}
  [ "$state" != Z ] && [ "$state" != X ] || return 1
  [ "${f[19]}" = "$start" ] || return 1
  # /usr/sbin/slurmctld and slurmd are alternatives symlinks (to slurmctld-wlm, slurmd-wlm): compare targets.
  [ "$(readlink -f "/proc/$pid/exe" 2>/dev/null)" = "$(readlink -f "$exe")" ] || return 1
}

# Record a child we just started: its PID cannot be reused before we exit, since we have not reaped it.
record() {
  local name=$1 pid=$2 exe=$3 fields
  fields=$(proc_fields "$pid") || die "$name (pid $pid) exited at once; see $STATE/log/$name.log"
  read -r -a f <<<"$fields"
  echo "$pid ${f[19]} $exe" >"$STATE/run/$name.rec"
}

# Stop one recorded daemon: SIGTERM, wait up to 15 s for it to exit (gone or zombie), then SIGKILL.
stop_daemon() {
  local name=$1 rec="$STATE/run/$1.rec" pid start exe i
  [ -f "$rec" ] || return 0
  read -r pid start exe <"$rec"
  if ! is_ours_and_alive "$pid" "$start" "$exe"; then
    log "$name (pid $pid) is not running (or the PID now belongs to another process): nothing to stop"
    rm -f "$rec"
    return 0
  fi
  kill -TERM "$pid" 2>/dev/null || true
  for ((i = 0; i < 150; i++)); do
    is_ours_and_alive "$pid" "$start" "$exe" || break
    sleep 0.1
  done
  if is_ours_and_alive "$pid" "$start" "$exe"; then
    log "$name (pid $pid) ignored SIGTERM for 15 s: SIGKILL"
    kill -KILL "$pid" 2>/dev/null || true
    for ((i = 0; i < 50; i++)); do
      is_ours_and_alive "$pid" "$start" "$exe" || break
      sleep 0.1
    done
  fi
  is_ours_and_alive "$pid" "$start" "$exe" && die "$name (pid $pid) still running after SIGKILL"
  log "stopped $name (pid $pid)"
  rm -f "$rec"
}

daemon_running() {
  local rec="$STATE/run/$1.rec" pid start exe
  [ -f "$rec" ] || return 1
  read -r pid start exe <"$rec"
  is_ours_and_alive "$pid" "$start" "$exe"
}

port_in_use() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

install_if_missing() {
  local missing=0 b t0
  for b in "${BINARIES[@]}"; do [ -x "$b" ] || missing=1; done
  if [ "$missing" = 0 ]; then
    log "slurm and munge already installed ($(/usr/sbin/slurmctld -V 2>/dev/null || echo '?'))"
    return 0
  fi
  [ "$(id -u)" = 0 ] || die "slurm/munge are not installed and installing needs root"
  t0=$(now)
  log "installing ${PACKAGES[*]} (apt-get update first)"
  DEBIAN_FRONTEND=noninteractive apt-get update -q >"${TMPDIR:-/tmp}/ilc-slurm-apt.log" 2>&1 ||
    die "apt-get update failed; see ${TMPDIR:-/tmp}/ilc-slurm-apt.log"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${PACKAGES[@]}" \
    >>"${TMPDIR:-/tmp}/ilc-slurm-apt.log" 2>&1 ||
    die "apt-get install failed; see ${TMPDIR:-/tmp}/ilc-slurm-apt.log"
  for b in "${BINARIES[@]}"; do [ -x "$b" ] || die "$b still missing after installing ${PACKAGES[*]}"; done
  log "installed in $(elapsed "$t0") s ($(/usr/sbin/slurmctld -V))"
}

# Prepare a fresh state directory; only a directory that carries our marker (or is empty) is wiped.
fresh_state() {
  if [ -e "$STATE" ] && [ ! -e "$MARKER" ] && [ -n "$(ls -A "$STATE" 2>/dev/null)" ]; then
    die "$STATE exists, is not empty and is not an ilc-slurm state directory: choose another ILC_SLURM_STATE"
  fi
  rm -rf "$STATE"
  mkdir -p "$STATE"/{etc,munge,spool/ctld,spool/d,log,run,jobs}
  touch "$MARKER"
  chmod 0755 "$STATE" "$STATE/munge" "$STATE/log" "$STATE/run"
}

write_config() {
  local hw cpus mem
  hw=$(/usr/sbin/slurmd -C 2>/dev/null | head -n 1) || die "slurmd -C failed"
  cpus=$(sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' <<<"$hw")
  mem=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$hw")
  [ -n "$cpus" ] && [ -n "$mem" ] || die "cannot read CPUs/RealMemory from 'slurmd -C': $hw"
  cat >"$CONF" <<EOF
# Written by tests/slurm/cluster.sh: a one-node localhost cluster for tests. slurmd -C said: $hw
ClusterName=ilclocal
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCKET
StateSaveLocation=$STATE/spool/ctld
SlurmdSpoolDir=$STATE/spool/d
SlurmctldPidFile=$STATE/run/slurmctld.pid
SlurmdPidFile=$STATE/run/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MaxArraySize=$MAX_ARRAY_SIZE
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=300
KillWait=10
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
}

# Processes of this cluster that outlived their daemons (only after a failure, e.g. a controller that died with
# jobs running, so scancel could not end them). Ours, verifiably: a slurmstepd (which overwrites its environment
# with its process title) holding this cluster's $STATE/log/slurmd.log open, and job processes whose environment
# has SLURM_CONF=$CONF together with a SLURM_JOB_ID.
reap_leftovers() {
  local p e fd pids=() me=$$ i stepd log="$STATE/log/slurmd.log"
  stepd=$(readlink -f /usr/sbin/slurmstepd)
  for p in /proc/[0-9]*; do
    p=${p#/proc/}
    e=/proc/$p/environ
    [ "$p" = "$me" ] && continue
    local mine=0
    if [ "$(readlink -f "/proc/$p/exe" 2>/dev/null)" = "$stepd" ]; then
      for fd in /proc/"$p"/fd/*; do
        [ "$(readlink "$fd" 2>/dev/null)" = "$log" ] && mine=1 && break
      done
    elif grep -qzx "SLURM_CONF=$CONF" "$e" 2>/dev/null && grep -qz '^SLURM_JOB_ID=' "$e" 2>/dev/null; then
      mine=1
    fi
    if [ "$mine" = 1 ] && [ "$(proc_fields "$p" | cut -d' ' -f1)" != Z ]; then pids+=("$p"); fi
  done
  [ "${#pids[@]}" = 0 ] && return 0
  log "leftover processes of this cluster: ${pids[*]} ($(for p in "${pids[@]}"; do printf '%s; ' "$(tr '\0\n' '  ' <"/proc/$p/cmdline" 2>/dev/null | head -c 40)"; done)): SIGKILL"
  kill -KILL "${pids[@]}" 2>/dev/null || true
  for ((i = 0; i < 50; i++)); do
    local alive=0
    for p in "${pids[@]}"; do
      [ -e "/proc/$p/stat" ] && [ "$(proc_fields "$p" | cut -d' ' -f1)" != Z ] && alive=1
    done
    [ "$alive" = 0 ] && return 0
    sleep 0.1
  done
  log "warning: leftover processes still alive: ${pids[*]}"
}

start_munge() {
  head -c 1024 /dev/urandom >"$STATE/munge/munge.key"
  chmod 0600 "$STATE/munge/munge.key"
  /usr/sbin/munged -F --socket="$SOCKET" --key-file="$STATE/munge/munge.key" \
    --pid-file="$STATE/run/munged.pid" --log-file="$STATE/log/munged.log" \
    --seed-file="$STATE/munge/munged.seed" </dev/null >>"$STATE/log/munged.out" 2>&1 &
  record munged $! /usr/sbin/munged
  local i
  for ((i = 0; i < 100; i++)); do
    if munge -n -S "$SOCKET" 2>/dev/null | unmunge -S "$SOCKET" >/dev/null 2>&1; then return 0; fi
    daemon_running munged || die "munged exited: $(tail -n 5 "$STATE/log/munged.log" "$STATE/log/munged.out" 2>/dev/null)"
    sleep 0.1
  done
  die "munged does not answer on $SOCKET after 10 s"
}

start_slurm() {
  export SLURM_CONF="$CONF"
  /usr/sbin/slurmctld -D -f "$CONF" </dev/null >>"$STATE/log/slurmctld.out" 2>&1 &
  record slurmctld $! /usr/sbin/slurmctld
  /usr/sbin/slurmd -D -N localhost -f "$CONF" </dev/null >>"$STATE/log/slurmd.out" 2>&1 &
  record slurmd $! /usr/sbin/slurmd
  local i state=""
  for ((i = 0; i < 300; i++)); do
    daemon_running slurmctld || die "slurmctld exited: $(tail -n 20 "$STATE/log/slurmctld.log" "$STATE/log/slurmctld.out" 2>/dev/null)"
    daemon_running slurmd || die "slurmd exited: $(tail -n 20 "$STATE/log/slurmd.log" "$STATE/log/slurmd.out" 2>/dev/null)"
    state=$(sinfo -h -n localhost -o %T 2>/dev/null || true)
    [ "$state" = idle ] && return 0
    sleep 0.1
  done
  die "node not idle after 30 s (state '$state'): $(sinfo -R 2>&1); see $STATE/log/"
}

cmd_start() {
  local t0 t1
  [ "$(id -u)" = 0 ] || die "the localhost cluster runs its daemons as root: run as root"
  t0=$(now)
  install_if_missing
  if daemon_running slurmctld && daemon_running slurmd && daemon_running munged; then
    log "already running from $STATE"
    return 0
  fi
  if [ -e "$MARKER" ]; then cmd_stop; fi
  port_in_use "$PORT" && die "port $PORT is in use (another Slurm?): set ILC_SLURM_PORT"
  port_in_use "$((PORT + 1))" && die "port $((PORT + 1)) is in use (another slurmd?): set ILC_SLURM_PORT"
  t1=$(now)
  # A start that fails half-way stops whatever it had started.
  trap 'rc=$?; if [ "$rc" != 0 ]; then log "start failed: stopping what was started"; cmd_stop || true; fi' EXIT
  fresh_state
  write_config
  start_munge
  start_slurm
  log "started in $(elapsed "$t1") s (total with install check $(elapsed "$t0") s): state $STATE"
  log "clients: eval \"\$(bash $0 env)\"   (SLURM_CONF=$CONF)"
}

cmd_stop() {
  [ -e "$MARKER" ] || {
    log "no cluster state at $STATE: nothing to stop"
    return 0
  }
  export SLURM_CONF="$CONF"
  if daemon_running slurmctld; then
    local i
    scancel --quiet --full --user=root 2>/dev/null || true
    for ((i = 0; i < 300; i++)); do
      [ -z "$(squeue -h -o %i 2>/dev/null)" ] && break
      sleep 0.1
    done
    [ -z "$(squeue -h -o %i 2>/dev/null)" ] || log "warning: jobs still queued after 30 s: $(squeue 2>&1)"
  fi
  stop_daemon slurmd
  stop_daemon slurmctld
  stop_daemon munged
  reap_leftovers
}

cmd_env() {
  [ -f "$CONF" ] || die "no cluster config at $CONF: run '$0 start' first"
  printf 'export SLURM_CONF=%q\n' "$CONF"
  printf 'export ILC_SLURM_STATE=%q\n' "$STATE"
}

cmd_status() {
  local d
  for d in munged slurmctld slurmd; do
    if daemon_running "$d"; then echo "$d: running ($(cut -d' ' -f1 "$STATE/run/$d.rec"))"; else echo "$d: not running"; fi
  done
  if daemon_running slurmctld; then
    SLURM_CONF="$CONF" sinfo -N -o '%N %T %c %m' || true
  fi
}

case "${1:-}" in
  start) cmd_start ;;
  stop) cmd_stop ;;
  env) cmd_env ;;
  status) cmd_status ;;
  *) die "usage: $0 start|stop|env|status" ;;
esac
