#!/usr/bin/env bash
# End-to-end test of ilc-sweep on a real (localhost) Slurm: the merged results of a study run as a Slurm
# job array must equal a single-machine run of the same study.
#
#   bash tests/slurm/e2e.sh [STUDY]     (as root; starts and stops its own cluster)
#
# Environment: ILC_E2E_STUDY    study file (default tests/slurm/e2e-study.toml, else studies/quickstart.toml)
#              ILC_E2E_SIGNAL_STUDY  study of stage 4 (default tests/slurm/e2e-signal.toml: long enough that a
#                               task is still running when USR1 arrives); `none` skips stage 4, whose
#                               checks are specific to the real binary (the stand-in in fake/ needs it)
#              ILC_E2E_SHARDS   shard count of the main run (default 4: more tasks than the node's 2 CPUs)
#              ILC_E2E_PROFILE  release (default) or debug build of ilc-sweep (with ILC_E2E_BIN: how that binary
#                               was built; a release binary gets a longer signal study, see stage 4)
#              ILC_PYTHON       Python with pyarrow (default .venv/bin/python, which scripts/test-all.sh makes)
#              ILC_E2E_VOLATILE comma-separated columns allowed to differ between runs (default wall_us)
#              ILC_E2E_BIN      use this binary instead of building one; the harness checks itself with the
#                               stand-in in tests/slurm/fake (needs ILC_WRITE_SBATCH, the write_sbatch example):
#                               ILC_E2E_BIN=tests/slurm/fake/ilc-sweep ILC_E2E_SIGNAL_STUDY=none bash tests/slurm/e2e.sh tests/slurm/fake/study.toml
#              ILC_E2E_KEEP     keep the work folder after a failure
# Exit codes: 0 all checks passed; 1 a check failed; 77 nothing was run because ilc-sweep does not have the
# subcommands yet (or no study file exists). Not root: a loud SKIPPED line and exit 0.
#
# What it expects of the binary (0-based shard indices everywhere):
#   ilc-sweep run STUDY --out DIR --threads T                    whole study, single machine
#   ilc-sweep run STUDY --shard I/N --out DIR --threads T        one shard (what the array tasks run); several
#                                                                shards write into one DIR at once, from any host;
#                                                                resumes by job key, also across another N
#   ilc-sweep slurm STUDY --shards N --out DIR [--throttle K] [--cpus-per-task C] [--time T]
#                                                                writes DIR/_slurm/{*.sbatch,submit.sh,options.json}
#                                                                (rewriting them when run again) with its own
#                                                                absolute path as the binary the tasks run
#   ilc-sweep collect DIR      exit 0 and DIR/_SUCCESS when every planned job is committed exactly once;
#                              otherwise non-zero, no _SUCCESS, and one ready-to-run line per array to rerun:
#                              `sbatch --array=LIST /abs/DIR/_slurm/SCRIPT` (LIST of array task ids)
#   ilc-sweep status DIR       exit 0, per-shard progress, while the tasks run and after
#
# Stages: 1. single-machine run; 2. the array (N shards, submit.sh), status while it runs, collect, compare;
# 3. half an array, collect lists the other half, finish under a different shard count, collect, compare;
# 4. a single-machine run of the longer signal study, then that study as a 2-task array; USR1 to task 0 once it
# has committed a part (as --signal=B:USR1 does before a time limit): task 0 must exit 3 (FAILED 3:0, i.e.
# committed and exited, not killed) with some but not all of its jobs committed, task 1 COMPLETED 0:0; collect
# exits 5 and prints exactly `sbatch --array=0 SCRIPT`; the rerun skips the committed jobs (its log's counts);
# collect, compare.
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD

if [ "$(id -u)" != 0 ]; then
  echo "!!!!!!!! SKIPPED tests/slurm/e2e.sh: the localhost Slurm cluster needs root (CI runs as root) !!!!!!!!" >&2
  exit 0
fi

study=${1:-${ILC_E2E_STUDY:-}}
if [ -z "$study" ]; then
  for s in tests/slurm/e2e-study.toml studies/quickstart.toml; do
    if [ -f "$s" ]; then
      study=$s
      break
    fi
  done
fi
if [ -z "$study" ] || [ ! -f "$study" ]; then
  echo "e2e.sh: no study file (looked for ${study:-tests/slurm/e2e-study.toml and studies/quickstart.toml}): nothing run" >&2
  exit 77
fi
study=$(readlink -f "$study")
sig_study=${ILC_E2E_SIGNAL_STUDY:-tests/slurm/e2e-signal.toml}
if [ "$sig_study" != none ]; then
  [ -f "$sig_study" ] || { echo "e2e.sh: no signal study $sig_study (ILC_E2E_SIGNAL_STUDY=none skips stage 4)" >&2; exit 77; }
  sig_study=$(readlink -f "$sig_study")
fi
shards=${ILC_E2E_SHARDS:-4}
profile=${ILC_E2E_PROFILE:-release}
case $profile in
  release) build=(--release) ;;
  debug) build=() ;;
  *)
    echo "e2e.sh: ILC_E2E_PROFILE must be release or debug, not '$profile'" >&2
    exit 2
    ;;
esac

if [ -n "${ILC_E2E_BIN:-}" ]; then
  bin=$(readlink -f "$ILC_E2E_BIN")
  echo "== using $bin (ILC_E2E_BIN)"
else
  echo "== build ilc-sweep ($profile)"
  cargo build -q "${build[@]}" -p ilc-cli
  bin=$(readlink -f "${CARGO_TARGET_DIR:-$root/target}/$profile/ilc-sweep")
fi

# The subcommands must exist (clap prints "Usage: ilc-sweep SUB ..." for --help) with the flags used here.
missing=()
has() { # subcommand, flags its --help must mention...
  local sub=$1 help
  shift
  help=$("$bin" "$sub" --help 2>&1) || return 1
  grep -q "Usage: ilc-sweep $sub" <<<"$help" || return 1
  local f
  for f in "$@"; do grep -q -- "$f" <<<"$help" || return 1; done
}
has run --shard --out --threads || missing+=("run (--shard I/N --out DIR --threads T)")
has slurm --shards --out --cpus-per-task || missing+=("slurm (--shards N --out DIR --cpus-per-task C)")
has collect || missing+=("collect DIR")
has status || missing+=("status DIR")
if [ "${#missing[@]}" -gt 0 ]; then
  echo "e2e.sh: $bin does not have these subcommands yet, so the localhost-Slurm end-to-end test cannot run:" >&2
  printf '  ilc-sweep %s\n' "${missing[@]}" >&2
  echo "e2e.sh: nothing was run (exit 77). tests/slurm/smoke.sh checks the cluster and the generated scripts meanwhile." >&2
  exit 77
fi

python=${ILC_PYTHON:-$root/.venv/bin/python}
if ! "$python" -c 'import pyarrow' 2>/dev/null; then
  echo "e2e.sh: $python cannot import pyarrow (needed to compare results): run scripts/test-all.sh once, or set ILC_PYTHON" >&2
  exit 1
fi

export ILC_SLURM_STATE=${ILC_SLURM_STATE:-/tmp/ilc-slurm-e2e}
cluster="$root/tests/slurm/cluster.sh"
work=$(mktemp -d /tmp/ilc-e2e.XXXXXX)
pass=0
fail=0
cleanup() {
  local rc=$?
  bash "$cluster" stop || rc=1
  if [ "$rc" = 0 ] || [ -z "${ILC_E2E_KEEP:-}" ]; then rm -rf "$work"; else echo "kept $work"; fi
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

wait_jobs() { # job ids...: poll squeue until none is pending or running
  local ids deadline=$((SECONDS + ${WAIT_TIMEOUT:-900})) out
  ids=$(IFS=,; echo "$*")
  while :; do
    out=$(squeue -h -o '%i %T' -j "$ids" 2>&1) || { bad "squeue -j $ids: $out"; return 1; }
    [ -z "$out" ] && return 0
    ((SECONDS <= deadline)) || { bad "jobs $ids still queued after ${WAIT_TIMEOUT:-900} s: $out"; return 1; }
    sleep 0.5
  done
}
task_states() { # "TASK STATE EXIT" per task of an array job (accounting is off; MinJobAge keeps them)
  scontrol show job -o "$1" | sed -n 's/.*ArrayTaskId=\([0-9]*\) .*JobState=\([A-Z_]*\) .*ExitCode=\([0-9:]*\).*/\1 \2 \3/p' | sort -n
}
all_completed() { # job ids...: every task COMPLETED 0:0
  local j s rc=0
  for j in "$@"; do
    s=$(task_states "$j")
    if [ -z "$s" ] || grep -qv ' COMPLETED 0:0$' <<<"$s"; then
      bad "array $j: not every task COMPLETED 0:0: $(echo $s); logs: $(tail -n 5 "$work"/*/_slurm/logs/"${j}"_*.out 2>/dev/null)"
      rc=1
    fi
  done
  return $rc
}
submit_all() { # DIR: runs DIR/_slurm/submit.sh, prints the array job ids
  bash "$1/_slurm/submit.sh" | sed -n 's/.*array job \([0-9]*\)$/\1/p'
}
compare() { # DIR-A DIR-B: same rows in every table (sorted by key), no duplicate job keys
  "$python" - "$1" "$2" <<'PY'
import glob, math, os, sys
import pyarrow as pa, pyarrow.parquet as pq
a, b = sys.argv[1], sys.argv[2]
volatile = {c for c in os.environ.get("ILC_E2E_VOLATILE", "wall_us").split(",") if c}
order = {"jobs": ["job_key"], "curves": ["job_key", "trial"], "signals": ["job_key", "trial", "t"]}
def load(d, t):
    files = sorted(glob.glob(os.path.join(d, t, "*.parquet")))
    if not files:
        return None
    tab = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    return tab.sort_by([(k, "ascending") for k in order[t]])
def same(x, y):
    if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
        return True
    return x == y
problems, rows = [], {}
for t in order:
    ta, tb = load(a, t), load(b, t)
    if ta is None and tb is None:
        continue
    if ta is None or tb is None:
        problems.append(f"{t}: present in only one folder")
        continue
    rows[t] = ta.num_rows
    if t == "jobs":
        for name, tab in (("single", ta), ("cluster", tb)):
            keys = tab.column("job_key").to_pylist()
            if len(keys) != len(set(keys)):
                problems.append(f"jobs: {name} has {len(keys) - len(set(keys))} duplicate job keys")
    if ta.num_rows != tb.num_rows:
        problems.append(f"{t}: {ta.num_rows} rows vs {tb.num_rows}")
        continue
    if set(ta.column_names) != set(tb.column_names):
        problems.append(f"{t}: columns differ: {sorted(set(ta.column_names) ^ set(tb.column_names))}")
        continue
    for c in ta.column_names:
        if c in volatile:
            continue
        xa, xb = ta.column(c).to_pylist(), tb.column(c).to_pylist()
        bad = [i for i, (x, y) in enumerate(zip(xa, xb)) if not same(x, y)]
        if bad:
            i = bad[0]
            problems.append(f"{t}.{c}: {len(bad)} rows differ, first at row {i}: {xa[i]!r} vs {xb[i]!r}")
if not rows:
    problems.append("no Parquet part files in either folder")
print("rows compared:", rows)
for p in problems:
    print("difference:", p)
sys.exit(1 if problems else 0)
PY
}
check_compare() { # description, DIR [REFERENCE (default: the single-machine run of stage 1)]
  if compare "${3:-$work/single}" "$2" >"$work/compare.out" 2>&1; then
    ok "$1: $(cat "$work/compare.out")"
  else
    bad "$1: $(cat "$work/compare.out")"
  fi
}
collect_ok() { # DIR: collect exits 0 and writes _SUCCESS
  local out rc=0
  out=$("$bin" collect "$1" 2>&1) || rc=$?
  echo "$out" | sed 's/^/  collect: /'
  if [ "$rc" = 0 ] && [ -e "$1/_SUCCESS" ]; then ok "collect $1: complete, _SUCCESS written"; else bad "collect $1: exit $rc, _SUCCESS $([ -e "$1/_SUCCESS" ] && echo present || echo absent)"; fi
}

bash "$cluster" start
eval "$(bash "$cluster" env)"

echo "== 1. single-machine run of $study"
t=$SECONDS
"$bin" run "$study" --out "$work/single" --threads 2
echo "single-machine run: $((SECONDS - t)) s"

echo "== 2. $shards shards as a Slurm array"
main="$work/array"
"$bin" slurm "$study" --shards "$shards" --out "$main" --cpus-per-task 1 --time 30
t=$SECONDS
mapfile -t jobs < <(submit_all "$main")
[ "${#jobs[@]}" -ge 1 ] || bad "submit.sh printed no array job id"
if "$bin" status "$main" >"$work/status.out" 2>&1; then ok "status while running: $(head -n 3 "$work/status.out" | tr '\n' ' ')"; else bad "status while running: $(cat "$work/status.out")"; fi
wait_jobs "${jobs[@]}"
echo "array of $shards: $((SECONDS - t)) s"
all_completed "${jobs[@]}" && ok "every array task COMPLETED 0:0"
collect_ok "$main"
check_compare "array == single machine" "$main"
if "$bin" status "$main" >"$work/status.out" 2>&1; then ok "status after: $(tail -n 2 "$work/status.out" | tr '\n' ' ')"; else bad "status after: $(cat "$work/status.out")"; fi

echo "== 3. half an array, then the rest under another shard count"
part="$work/partial"
"$bin" slurm "$study" --shards 4 --out "$part" --cpus-per-task 1 --time 30
script=$(ls "$part"/_slurm/*.sbatch)
id=$(sbatch --parsable --array=0,2 "$script")
wait_jobs "$id"
rc=0
out=$("$bin" collect "$part" 2>&1) || rc=$?
echo "$out" | sed 's/^/  collect: /'
if [ "$rc" != 0 ] && [ ! -e "$part/_SUCCESS" ]; then ok "collect on half an array: exit $rc, no _SUCCESS"; else bad "collect on half an array: exit $rc"; fi
if grep -qx "sbatch --array=1,3 $script" <<<"$out"; then ok "collect prints the rerun of shards 1 and 3"; else bad "collect did not print 'sbatch --array=1,3 $script'"; fi
"$bin" slurm "$study" --shards 3 --out "$part" --cpus-per-task 1 --time 30
mapfile -t jobs < <(submit_all "$part")
wait_jobs "${jobs[@]}"
all_completed "${jobs[@]}" && ok "3-shard tasks over a 4-shard start COMPLETED 0:0"
collect_ok "$part"
check_compare "4-shard start finished by 3 shards == single machine" "$part"

stage4() {
# The signal study is sized for the test build (see its header). A release binary runs it in 1.5 s instead of
# 7.5 s on two threads, so a shard finished before its first commit and USR1 found nothing to interrupt. For a
# release binary, run a copy with a horizon 3x as long (N = 6001: the same jobs and rows; 6.7 s on two threads).
if [ "$profile" = release ] && [ "$sig_study" = "$(readlink -f tests/slurm/e2e-signal.toml)" ]; then
  grep -q '^horizon = 10.0$' "$sig_study" || bad "tests/slurm/e2e-signal.toml: no 'horizon = 10.0' line to lengthen for the release binary"
  sed 's/^horizon = 10.0$/horizon = 30.0/' "$sig_study" >"$work/e2e-signal-release.toml"
  sig_study=$work/e2e-signal-release.toml
fi
echo "== 4. USR1 to one running task of $sig_study, then resubmit what collect prints"
# A longer study than the main one, so the task is still running when the signal arrives: the signalled
# task must commit what it finished and exit 3 (ilc-sweep run's "interrupted", not killed by the signal),
# collect must list exactly that shard, and the rerun must resume from the committed jobs.
t=$SECONDS
"$bin" run "$sig_study" --out "$work/single-signal" --threads 2 --progress none
echo "single-machine run of $sig_study: $((SECONDS - t)) s"
sig="$work/signalled"
"$bin" slurm "$sig_study" --shards 2 --out "$sig" --cpus-per-task 1 --time 30
script=$(ls "$sig"/_slurm/*.sbatch)
t=$SECONDS
mapfile -t jobs < <(submit_all "$sig")
deadline=$((SECONDS + 60))
# Signal shard 0 once it has committed a part file, so the rerun has something to resume from.
until compgen -G "$sig/jobs/part-shard-0-of-2-*.parquet" >/dev/null || ((SECONDS > deadline)); do sleep 0.1; done
if compgen -G "$sig/jobs/part-shard-0-of-2-*.parquet" >/dev/null; then
  echo "  shard 0 committed a part after $((SECONDS - t)) s; USR1 to ${jobs[0]}_0"
  scancel --batch --signal=USR1 "${jobs[0]}_0" || bad "scancel --batch --signal=USR1 ${jobs[0]}_0 failed"
else
  bad "shard 0 committed no part file within 60 s"
fi
wait_jobs "${jobs[@]}"
states=$(task_states "${jobs[0]}" || true)
# (lower case: slurm_localhost.rs fails the suite on any "FAILED" in the output)
echo "  after USR1 ($((SECONDS - t)) s), task state exit: $(echo $states | tr 'A-Z' 'a-z')"
log0=$(ls "$sig"/_slurm/logs/"${jobs[0]}"_0.out 2>/dev/null || true)
# ilc-sweep run exits 3 on USR1 after committing (exit.rs); Slurm records a non-zero exit as FAILED 3:0, while
# a task killed by the signal itself would be FAILED 0:10.
if grep -qx '0 FAILED 3:0' <<<"$states"; then ok "signalled task 0 exited 3 (Slurm: failed 3:0, i.e. committed and exited, not killed)"; else bad "signalled task 0: expected '0 FAILED 3:0', got: $(echo $states)"; fi
if [ -n "$log0" ] && grep -q 'interrupted; finished jobs are committed' "$log0"; then ok "task 0's log says it was interrupted and committed"; else bad "task 0's log does not say 'interrupted; finished jobs are committed': $(tail -n 5 "$log0" 2>/dev/null)"; fi
if grep -qx '1 COMPLETED 0:0' <<<"$states"; then ok "unsignalled task 1 COMPLETED 0:0"; else bad "task 1: expected '1 COMPLETED 0:0', got: $(echo $states)"; fi
shard_counts() { # DIR SHARD: "PLANNED DONE STATE" from ilc-sweep status
  "$bin" status "$1" 2>/dev/null | awk -v s="$2" '$1 == s && NF >= 4 { print $2, $3, $4; exit }'
}
planned0= done0= state0=
read -r planned0 done0 state0 < <(shard_counts "$sig" 0) || true
echo "  status of shard 0 after USR1: ${done0:-?}/${planned0:-?} committed, ${state0:-?}"
if [ -n "${done0:-}" ] && [ "$state0" = partial ] && ((done0 > 0 && done0 < planned0)); then
  ok "shard 0 stopped early with $done0 of $planned0 jobs committed"
else
  bad "shard 0 after USR1: expected partial (0 < done < planned), status says '${planned0:-?} ${done0:-?} ${state0:-?}'"
fi
rc=0
out=$("$bin" collect "$sig" 2>&1) || rc=$?
echo "$out" | sed 's/^/  collect: /'
if [ "$rc" = 5 ] && [ ! -e "$sig/_SUCCESS" ]; then ok "collect after USR1: exit 5 (incomplete), no _SUCCESS"; else bad "collect after USR1: exit $rc (expected 5), _SUCCESS $([ -e "$sig/_SUCCESS" ] && echo present || echo absent)"; fi
mapfile -t cmds < <(grep '^sbatch --array=' <<<"$out")
if [ "${#cmds[@]}" = 1 ] && [ "${cmds[0]}" = "sbatch --array=0 $script" ]; then ok "collect lists exactly the rerun of shard 0: ${cmds[0]}"; else bad "collect after USR1: expected the one line 'sbatch --array=0 $script', got: ${cmds[*]:-nothing}"; fi
rerun=()
for c in "${cmds[@]}"; do
  read -r -a argv <<<"$c"
  rerun+=("$(sbatch --parsable "${argv[@]:1}")")
done
t=$SECONDS
if [ "${#rerun[@]}" -gt 0 ] && wait_jobs "${rerun[@]}" && all_completed "${rerun[@]}"; then
  ok "rerun COMPLETED 0:0 in $((SECONDS - t)) s"
  # The rerun's own log: "shard 0/2: P jobs, D already committed, T to run" and "N jobs in ..." (run.rs).
  log=$(cat "$sig"/_slurm/logs/"${rerun[0]}"_*.out 2>/dev/null || true)
  line=$(grep -o 'shard 0/2: [0-9]* jobs, [0-9]* already committed, [0-9]* to run' <<<"$log" | tail -n 1 || true)
  ran=$(sed -n 's/^ilc-sweep run: \([0-9]*\) jobs in .*/\1/p' <<<"$log" | tail -n 1)
  echo "  rerun: ${line:-no start line}; ran ${ran:-?} jobs"
  if [ "$line" = "shard 0/2: $planned0 jobs, $done0 already committed, $((planned0 - done0)) to run" ] && [ "$ran" = $((planned0 - done0)) ]; then
    ok "rerun resumed: skipped the $done0 committed jobs and ran the other $ran"
  else
    bad "rerun did not resume from the $done0 committed jobs of $planned0: '${line:-no start line}', ran ${ran:-?}"
  fi
else
  bad "the rerun of shard 0 did not complete"
fi
collect_ok "$sig"
check_compare "signalled and resumed == single machine" "$sig" "$work/single-signal"
}
if [ "$sig_study" != none ]; then
  stage4
else
  echo "!!!!!!!! SKIPPED stage 4 (USR1 and resume): ILC_E2E_SIGNAL_STUDY=none !!!!!!!!"
fi

echo "e2e: $pass passed, $fail failed"
[ "$fail" = 0 ]
