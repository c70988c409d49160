#!/usr/bin/env bash
# Proves the localhost-Slurm harness and the scripts ilc-slurm generates on a real Slurm, before
# `ilc-sweep run` exists: a stand-in binary takes ilc-sweep's place and records what each task asked of it.
#
#   bash tests/slurm/smoke.sh        (as root; starts and stops its own cluster, ILC_SLURM_STATE=/tmp/ilc-slurm-smoke)
#
# It checks, on a cluster configured with MaxArraySize=4:
#  1. a plain `sbatch --array=0-3 --wrap` array: one file per task, all COMPLETED;
#  2. that Slurm really refuses task id 4 (so the split is needed), and that the generated scripts for 10
#     shards (read MaxArraySize from scontrol) split into arrays of 4+4+2 whose tasks run shards 0..9 exactly
#     once, with --threads from SLURM_CPUS_PER_TASK, %A_%a logs, and throttle 1 holding across the chained
#     arrays (no two tasks overlap although the node has room for two);
#     squeue's tasks map back to their shards through the script each runs;
#  3. resubmitting shards 3 and 7 with the printed commands (local task ids 3 of array 0 and 3 of array 1)
#     reruns exactly those shards;
#  4. USR1 sent to the batch shell (`scancel --batch --signal=USR1`, the path --signal=B: takes) reaches the
#     exec'd binary, which exits 0 from its handler;
#  5. the time-based `--signal=B:USR1@50` with `--time=1` arrives on its own, well before the limit.
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD

if [ "$(id -u)" != 0 ]; then
  echo "!!!!!!!! SKIPPED tests/slurm/smoke.sh: the localhost Slurm cluster needs root (CI runs as root) !!!!!!!!" >&2
  exit 0
fi

export ILC_SLURM_STATE=${ILC_SLURM_STATE:-/tmp/ilc-slurm-smoke}
export ILC_SLURM_MAX_ARRAY_SIZE=4
cluster="$root/tests/slurm/cluster.sh"
work=$(mktemp -d /tmp/ilc-smoke.XXXXXX)
pass=0
fail=0
cleanup() {
  local rc=$?
  bash "$cluster" stop || rc=1
  rm -rf "$work"
  exit "$rc"
}
trap cleanup EXIT

ok() {
  echo "ok: $*"
  pass=$((pass + 1))
}
bad() {
  echo "FAILED: $*" >&2
  fail=$((fail + 1))
}
check() { # description, command...
  local what=$1
  shift
  if "$@"; then ok "$what"; else bad "$what"; fi
}

# Waits until none of the given jobs is pending or running: polls squeue (sbatch --wait polls slowly).
wait_jobs() {
  local ids deadline=$((SECONDS + ${WAIT_TIMEOUT:-120})) out
  ids=$(IFS=,; echo "$*")
  while :; do
    if ! out=$(squeue -h -o '%i %T' -j "$ids" 2>&1); then
      bad "squeue -j $ids failed: $out"
      return 1
    fi
    [ -z "$out" ] && return 0
    if ((SECONDS > deadline)); then
      bad "jobs $ids still queued after ${WAIT_TIMEOUT:-120} s: $out"
      return 1
    fi
    sleep 0.2
  done
}

# "TASK STATE EXIT" for every task of an array job, from scontrol (accounting is off; MinJobAge keeps them).
task_states() {
  scontrol show job -o "$1" | sed -n 's/.*ArrayTaskId=\([0-9]*\) .*JobState=\([A-Z_]*\) .*ExitCode=\([0-9:]*\).*/\1 \2 \3/p' | sort -n
}

t0=$SECONDS
bash "$cluster" start
eval "$(bash "$cluster" env)"
echo "cluster up in $((SECONDS - t0)) s"

# The stand-in for ilc-sweep: `run STUDY --shard I/N --out DIR --threads T`.
fake="$work/bin/ilc-sweep"
mkdir -p "$work/bin"
cat >"$fake" <<'EOF'
#!/bin/bash
set -eu
[ "$1" = run ] || { echo "stand-in: expected 'run', got '$1'" >&2; exit 64; }
study=$2; shift 2
while [ $# -gt 0 ]; do
  case $1 in
    --shard) shard=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --threads) threads=$2; shift 2 ;;
    *) echo "stand-in: unknown flag $1" >&2; exit 64 ;;
  esac
done
i=${shard%/*}
mkdir -p "$out/done"
if [ "${FAKE_MODE:-}" = wait-signal ]; then
  trap 'echo "USR1 $(date +%s.%N)" > "$out/done/signal-$i"; exit 0' USR1
  date +%s.%N > "$out/done/ready-$i"
  for _ in $(seq 1 1200); do sleep 0.1; done
  exit 7
fi
start=$(date +%s.%N)
sleep 0.3
echo "$shard $threads $study ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID} $start $(date +%s.%N)" >> "$out/done/shard-$i"
EOF
chmod +x "$fake"

echo "== 1. plain array of 4 tasks"
mkdir -p "$work/plain"
t1=$SECONDS
id=$(sbatch --parsable --array=0-3 -o "$work/plain/%A_%a.log" \
  --wrap "echo \$SLURM_ARRAY_TASK_ID of \$SLURM_ARRAY_TASK_COUNT > $work/plain/task-\$SLURM_ARRAY_TASK_ID")
wait_jobs "$id"
echo "4 tasks in $((SECONDS - t1)) s"
check "4 task files with their own id" bash -c "for i in 0 1 2 3; do grep -qx \"\$i of 4\" $work/plain/task-\$i || exit 1; done"
check "4 %A_%a logs" test "$(ls "$work/plain"/"${id}"_*.log | wc -l)" = 4
states=$(task_states "$id")
check "all tasks COMPLETED 0:0 ($(echo $states))" test "$(grep -c ' COMPLETED 0:0$' <<<"$states")" = 4

echo "== 2. generated scripts: 10 shards, MaxArraySize from the cluster, throttle 1"
if out=$(sbatch --parsable --array=0-4 --wrap true 2>&1); then
  bad "sbatch accepted task id 4 with MaxArraySize=4 (job $out)"
else
  ok "Slurm refuses --array=0-4 with MaxArraySize=4: $out"
fi
cargo build -q -p ilc-slurm --example write_sbatch
gen="${CARGO_TARGET_DIR:-$root/target}/debug/examples/write_sbatch"
out="$work/results"
"$gen" "$work/study.toml" "$out" "$fake" 10 --max-array-size cluster --throttle 1 >"$work/written"
cat "$work/written"
check "3 array scripts + submit.sh" test "$(wc -l <"$work/written")" = 4
check "split read from the cluster" grep -q 'MaxArraySize 4 from scontrol show config' "$out/_slurm/ilc-study.0.sbatch"
t2=$SECONDS
bash "$out/_slurm/submit.sh" | tee "$work/submitted"
mapfile -t jobs < <(sed -n 's/.*array job \([0-9]*\)$/\1/p' "$work/submitted")
# Right after submission (throttle 1, about 1 s a task) nearly all shards are queued: squeue --me, mapped
# back to shards through each task's script, must show them once each, as pending or running.
"$gen" "$work/study.toml" "$out" "$fake" 10 --max-array-size cluster --throttle 1 --queue >"$work/queue"
sed 's/^/  queued: /' "$work/queue"
check "squeue maps >= 8 of 10 shards to their tasks, once each, PENDING or RUNNING" bash -c "
  [ \$(wc -l < $work/queue) -ge 8 ] && [ -z \"\$(cut -d' ' -f1 $work/queue | sort | uniq -d)\" ] &&
  awk '\$1 < 0 || \$1 > 9 || (\$2 != \"PENDING\" && \$2 != \"RUNNING\" && \$2 != \"COMPLETING\") { exit 1 }' $work/queue"
check "3 array jobs submitted" test "${#jobs[@]}" = 3
wait_jobs "${jobs[@]}"
echo "10 throttled tasks in $((SECONDS - t2)) s"
for i in $(seq 0 9); do
  if [ "$(wc -l <"$out/done/shard-$i" 2>/dev/null || echo 0)" != 1 ]; then bad "shard $i ran $(wc -l <"$out/done/shard-$i" 2>/dev/null || echo 0) times"; fi
done
check "every shard 0..9 ran exactly once, as I/10 with 1 thread and the study path" \
  bash -c "for i in \$(seq 0 9); do grep -q \"^\$i/10 1 $work/study.toml \" $out/done/shard-\$i || exit 1; done"
check "shards 4-7 ran as tasks 0-3 of the second array" \
  bash -c "for i in 4 5 6 7; do grep -q \" ${jobs[1]}_\$((i - 4)) \" $out/done/shard-\$i || exit 1; done"
check "10 %A_%a logs naming their shard" \
  bash -c "test \$(grep -l 'ilc-sweep: shard [0-9]*/10 as ' $out/_slurm/logs/*.out | wc -l) = 10"
# Throttle 1: sorted by start, each task starts after the previous one ended.
overlaps=$(cat "$out"/done/shard-* | awk '{print $5, $6}' | sort -n |
  awk 'NR > 1 && $1 < end { n++ } { end = $2 } END { print n + 0 }')
check "throttle 1 held across the chained arrays (overlapping tasks: $overlaps)" test "$overlaps" = 0
for j in "${jobs[@]}"; do
  states=$(task_states "$j")
  check "array $j: every task COMPLETED 0:0" test -z "$(grep -v ' COMPLETED 0:0$' <<<"$states")"
done

echo "== 3. resubmit shards 3 and 7"
mapfile -t cmds < <("$gen" "$work/study.toml" "$out" "$fake" 10 --max-array-size cluster --throttle 1 --resubmit 3,7)
printf '  %s\n' "${cmds[@]}"
check "two commands with local ids" test "${cmds[0]##*--array=}" = "3%1 $out/_slurm/ilc-study.0.sbatch" -a \
  "${cmds[1]##*--array=}" = "3%1 $out/_slurm/ilc-study.1.sbatch"
rerun=()
for c in "${cmds[@]}"; do
  rerun+=("$(${c/sbatch/sbatch --parsable})")
done
wait_jobs "${rerun[@]}"
check "shards 3 and 7 ran twice, the others once" bash -c "for i in \$(seq 0 9); do
  n=\$(wc -l < $out/done/shard-\$i); if [ \$i = 3 ] || [ \$i = 7 ]; then [ \$n = 2 ] || exit 1; else [ \$n = 1 ] || exit 1; fi; done"

echo "== 4. USR1 to the batch shell reaches the exec'd binary"
sig="$work/signal"
"$gen" "$work/study.toml" "$sig" "$fake" 2 --max-array-size cluster >/dev/null
id=$(FAKE_MODE=wait-signal sbatch --parsable "$sig/_slurm/ilc-study.sbatch")
deadline=$((SECONDS + 60))
until [ -e "$sig/done/ready-0" ] && [ -e "$sig/done/ready-1" ]; do
  ((SECONDS < deadline)) || { bad "stand-ins never became ready"; break; }
  sleep 0.2
done
scancel --batch --signal=USR1 "$id"
wait_jobs "$id"
check "both tasks got USR1 in their handler" test -e "$sig/done/signal-0" -a -e "$sig/done/signal-1"
states=$(task_states "$id")
check "and exited 0 ($(echo $states))" test "$(grep -c ' COMPLETED 0:0$' <<<"$states")" = 2

echo "== 5. --time=1 with --signal=B:USR1@50 signals on its own"
timed="$work/timed"
"$gen" "$work/study.toml" "$timed" "$fake" 1 --max-array-size cluster --time 1 --signal-lead 50 >/dev/null
check "script asks for --time=00:01:00 and B:USR1@50" grep -q -- '--signal=B:USR1@50' "$timed/_slurm/ilc-study.sbatch"
id=$(FAKE_MODE=wait-signal sbatch --parsable "$timed/_slurm/ilc-study.sbatch")
WAIT_TIMEOUT=100 wait_jobs "$id"
if [ -e "$timed/done/signal-0" ]; then
  after=$(awk -v a="$(cat "$timed/done/ready-0")" '{ printf "%.1f", $2 - a }' "$timed/done/signal-0")
  ok "USR1 arrived ${after} s after the start (limit 60 s, asked for 50 s before it)"
else
  bad "no USR1 before the time limit; log: $(cat "$timed"/_slurm/logs/*.out)"
fi
states=$(task_states "$id")
check "task COMPLETED 0:0, not TIMEOUT ($(echo $states))" grep -q ' COMPLETED 0:0$' <<<"$states"

echo "== stop"
recs=$(cat "$ILC_SLURM_STATE"/run/*.rec)
bash "$cluster" stop
alive=0
while read -r pid start exe; do
  if [ -e "/proc/$pid/stat" ]; then
    st=$(cut -d')' -f2- "/proc/$pid/stat" | awk '{print $1}')
    [ "$st" = Z ] || alive=1
  fi
done <<<"$recs"
check "no daemon left running after stop" test "$alive" = 0

echo "smoke: $pass passed, $fail failed"
[ "$fail" = 0 ]
