#!/usr/bin/env bash
# Peak resident memory of `ilc-sweep run` on a 1,000,000-job summary-only study (issue 4: under 1 GiB
# whatever the study size). Writes the study to a temporary folder, runs it under `/usr/bin/time -v`,
# prints the maximum resident set size and the run's own summary, and checks the target.
#
#   bash benches/memory_1m.sh
#   ILC_SWEEP=/path/to/ilc-sweep THREADS=2 bash benches/memory_1m.sh
#
# Environment:
#   ILC_SWEEP   the ilc-sweep binary (default: `cargo build --release --bin ilc-sweep`, then the release binary
#               of $CARGO_TARGET_DIR or ./target)
#   THREADS     worker threads (default: all cores)
#   KEEP=1      keep the results folder (its path is printed)
#   RESUME=1    after the full run, run the same command again (every job already committed) and report its
#               peak too: the memory of loading 10^6 committed keys
#
# The study: paper E3's regular system, fast law on a 100 x 100 x 10 x 10 grid of (Lp1, Ld1, Lp2, Ld2),
# N = 21 samples, at most 10 trials, record = "summary" (one jobs row per job, no curves). 100 distinct
# K2 = Lp2 - Ld2 values give 100 lifted operators.
#
# Exit status: 0 peak below 1 GiB, 1 above (or the run failed), 2 GNU time is missing
# (`apt-get install time`).
set -euo pipefail
cd "$(dirname "$0")/.."

if [ ! -x /usr/bin/time ]; then
  echo "memory_1m.sh: /usr/bin/time (GNU time) is missing; apt-get install time" >&2
  exit 2
fi
if [ -z "${ILC_SWEEP:-}" ]; then
  cargo build --release --bin ilc-sweep >&2
  ILC_SWEEP="${CARGO_TARGET_DIR:-target}/release/ilc-sweep"
fi
THREADS_ARGS=()
if [ -n "${THREADS:-}" ]; then THREADS_ARGS=(--threads "$THREADS"); fi

work=$(mktemp -d)
cleanup() { if [ "${KEEP:-0}" != 1 ]; then rm -rf "$work"; else echo "kept $work" >&2; fi; }
trap cleanup EXIT

cat > "$work/memory-1m.toml" <<'EOF'
[study]
name = "memory-1m"
description = "1,000,000 summary-only jobs: peak-memory benchmark"

[sampling]
dt = 0.05
horizon = 1.0

[[plants]]
name = "regular"
kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]

[[references]]
name = "sin5t"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains = { lp1 = { linspace = [0.05, 0.95, 100] }, ld1 = { linspace = [0.0, 0.2, 100] }, lp2 = { linspace = [0.0, 0.45, 10] }, ld2 = { linspace = [0.0, 0.09, 10] } }

[run]
max_trials = 10
tolerance = 1e-6
tolerance_norm = 2
norms = [2, "inf"]

[output]
record = "summary"
EOF

"$ILC_SWEEP" plan "$work/memory-1m.toml" | sed -n 2,3p

peak() {  # $1: log of /usr/bin/time -v
  awk -F': ' '/Maximum resident set size/ {print $2}' "$1"
}
measure() {  # $1: label; runs the study, prints its peak
  local log="$work/time-$1.log"
  local start end
  start=$(date +%s.%N)
  if ! /usr/bin/time -v -o "$log" "$ILC_SWEEP" run "$work/memory-1m.toml" --out "$work/results" \
      --progress plain "${THREADS_ARGS[@]}" 2> "$work/run-$1.log"; then
    cat "$work/run-$1.log" "$log" >&2
    echo "memory_1m.sh: the $1 run failed" >&2
    exit 1
  fi
  end=$(date +%s.%N)
  grep '^ilc-sweep run:' "$work/run-$1.log" >&2
  local kib
  kib=$(peak "$log")
  awk -v k="$kib" -v l="$1" -v s="$start" -v e="$end" \
    'BEGIN { printf "%s run: max RSS %d KiB = %.1f MiB (wall %.1f s)\n", l, k, k / 1024, e - s }'
  echo "$kib" > "$work/peak-$1"
}

measure full
if [ "${RESUME:-0}" = 1 ]; then measure resume; fi

kib=$(cat "$work/peak-full")
if [ "$kib" -ge $((1024 * 1024)) ]; then
  echo "memory_1m.sh: max RSS $kib KiB is above the 1 GiB target" >&2
  exit 1
fi
echo "ok: below the 1 GiB target"
