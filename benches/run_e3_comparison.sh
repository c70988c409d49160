#!/usr/bin/env bash
# bench-e3 end to end: the NumPy/SciPy baseline and the Rust engine on the same sweep, back to back, on this
# machine; prints trials per second of each and their ratio, then compares the engine's curves with the
# baseline's (joined on the gain values).
#
#   bash benches/run_e3_comparison.sh            # REPEAT=3 alternating runs, best of each
#   REPEAT=1 COMPARE_SLICE=1000 bash benches/run_e3_comparison.sh
#
# Environment:
#   ILC_SWEEP      path of the ilc-sweep binary (default: build it with cargo, then look in target/release)
#   BUILD=0        do not run `cargo build --release --bin ilc-sweep`
#   ILC_PYTHON     Python with tests/python-requirements.txt installed (default .venv/bin/python, created if absent)
#   REPEAT         alternating baseline/engine runs; the fastest of each is reported (default 3)
#   COMPARE_SLICE  compare only the baseline's first K jobs (default: all)
#   STUDY, ENGINE_OUT, BASE_OUT  study file and output directories (defaults below)
#   BASELINE_ARGS  one baseline configuration to time instead of the two default ones (lifted and lfilter)
#
# Exit status: 0 both ran and agree; 1 a check failed (self-check, engine error, comparison); 2 the engine is
# not available (not built, or `run` produced no results), the baseline figures are still printed.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD

STUDY=${STUDY:-studies/bench-e3.toml}
ENGINE_OUT=${ENGINE_OUT:-results/bench-e3}
BASE_OUT=${BASE_OUT:-results/bench-e3-numpy}
REPEAT=${REPEAT:-3}
COMPARE_SLICE=${COMPARE_SLICE:-}
# The grid and conventions, which studies/bench-e3.toml must match (see benches/README.md):
GRID_ARGS=(--lp1 0.0:0.6:100 --ld1 0.0:0.2:100 --lp2 0.2 --ld2 0.1 --dt 0.01 --horizon 2.0 --trials 50 --e0 e1)
# The baseline configurations timed each round (the faster one is the baseline; both are printed). Measured
# on this 2-core machine (benches/README.md): the lifted GEMM kernel split over 2 processes is fastest on a quiet
# machine; the lfilter kernel (no BLAS threads) degrades less when other work shares the cores.
if [ -z "${BASELINE_ARGS:-}" ]; then
  CONFIGS=("--method lifted --update error --workers 2 --chunk 250" "--method lfilter --update error --workers 2 --chunk 250")
else
  CONFIGS=("$BASELINE_ARGS")
fi

now() { date +%s.%N; }
fmt() { python3 -c 'import sys; print(f"{float(sys.argv[1]):,.0f}")' "$1"; }
ratio() { python3 -c 'import sys; a,b=map(float,sys.argv[1:]); print(f"{a/b:.2f}")' "$1" "$2"; }
min() { python3 -c 'import sys; print(f"{min(map(float, sys.argv[1:])):.3f}")' "$@"; }

# ---------------------------------------------------------------- Python for the baseline
PY=${ILC_PYTHON:-$root/.venv/bin/python}
if [ ! -x "$PY" ]; then
  echo "== creating .venv for the baseline (tests/python-requirements.txt)"
  python3 -m venv .venv
  PY=$root/.venv/bin/python
fi
"$PY" -m pip install --quiet --disable-pip-version-check -r tests/python-requirements.txt

# ---------------------------------------------------------------- the engine binary
engine_why=""
BIN=${ILC_SWEEP:-}
if [ -z "$BIN" ]; then
  if [ "${BUILD:-1}" != 0 ] && command -v cargo >/dev/null; then
    echo "== cargo build --release --bin ilc-sweep"
    if ! cargo build --release --quiet --bin ilc-sweep; then
      engine_why="cargo build --release --bin ilc-sweep failed"
    fi
  fi
  tdir=${CARGO_TARGET_DIR:-$root/target}
  if [ -x "$tdir/release/ilc-sweep" ]; then
    BIN=$tdir/release/ilc-sweep
  elif command -v ilc-sweep >/dev/null; then
    BIN=$(command -v ilc-sweep)
  fi
fi
if [ -z "$BIN" ] || [ ! -x "$BIN" ]; then
  engine_why=${engine_why:-"no ilc-sweep binary (set ILC_SWEEP, or build: cargo build --release --bin ilc-sweep)"}
  BIN=""
elif [ ! -f "$STUDY" ]; then
  engine_why="$STUDY does not exist (the engine side writes it)"
  BIN=""
fi

# ---------------------------------------------------------------- baseline self-check (untimed)
echo "== baseline self-check (batched kernels vs per-sample state-space recursion, 1e-9 relative)"
read -r -a EXTRA <<<"${CONFIGS[0]}"
if ! "$PY" benches/baseline_numpy.py "${GRID_ARGS[@]}" "${EXTRA[@]}" --self-check --no-write --out "$BASE_OUT"; then
  echo "FAIL: baseline self-check" >&2
  exit 1
fi

# ---------------------------------------------------------------- timed runs, alternating
declare -A base_int base_wall
eng_wall=()
base_trials=0 eng_trials=0 engine_ran=0
for ((r = 1; r <= REPEAT; r++)); do
  for ((c = 0; c < ${#CONFIGS[@]}; c++)); do
    read -r -a EXTRA <<<"${CONFIGS[c]}"
    echo "== run $r/$REPEAT: baseline ${CONFIGS[c]}"
    t0=$(now)
    json=$("$PY" benches/baseline_numpy.py "${GRID_ARGS[@]}" "${EXTRA[@]}" --json --out "$BASE_OUT")
    t1=$(now)
    echo "   $json"
    base_int[$c]="${base_int[$c]:-} $("$PY" -c 'import json,sys; print(json.loads(sys.argv[1])["seconds"])' "$json")"
    base_wall[$c]="${base_wall[$c]:-} $(python3 -c "print($t1 - $t0)")"
    base_trials=$("$PY" -c 'import json,sys; print(json.loads(sys.argv[1])["trials"])' "$json")
  done

  if [ -n "$BIN" ]; then
    echo "== run $r/$REPEAT: engine: $BIN run $STUDY --fresh --out $ENGINE_OUT"
    t0=$(now)
    set +e
    "$BIN" run "$STUDY" --fresh --out "$ENGINE_OUT"
    rc=$?
    set -e
    t1=$(now)
    if [ $rc -ne 0 ]; then
      echo "FAIL: the engine exited with status $rc" >&2
      exit 1
    fi
    # A binary whose `run` is not implemented yet may exit 0 without writing anything: check for fresh output.
    fresh=$("$PY" - "$ENGINE_OUT" "$t0" <<'EOF'
import os, sys
root, t0 = sys.argv[1], float(sys.argv[2])
def fresh(name):
    for cand in (os.path.join(root, name), os.path.join(root, name + ".parquet")):
        if os.path.isdir(cand):
            files = [os.path.join(cand, f) for f in os.listdir(cand) if f.endswith(".parquet")]
            return bool(files) and all(os.path.getmtime(f) >= t0 - 1 for f in files)
        if os.path.isfile(cand):
            return os.path.getmtime(cand) >= t0 - 1
    return False
print(int(fresh("jobs") and fresh("curves")))
EOF
)
    if [ "$fresh" != 1 ]; then
      engine_why="'$BIN run' exited 0 but wrote no fresh jobs/curves tables under $ENGINE_OUT (run not implemented yet?)"
      BIN=""
      continue
    fi
    engine_ran=1
    eng_wall+=("$(python3 -c "print($t1 - $t0)")")
    eng_trials=$("$PY" -c '
import sys, os, pyarrow.parquet as pq
p = os.path.join(sys.argv[1], "curves")
print(pq.read_metadata(p + ".parquet").num_rows if os.path.isfile(p + ".parquet") else
      sum(pq.read_metadata(os.path.join(p, f)).num_rows for f in os.listdir(p) if f.endswith(".parquet")))
' "$ENGINE_OUT")
  fi
done

# ---------------------------------------------------------------- report
# The host, since the figures depend on it (an AVX-512 and an AVX2-only host of this workplace gave 8.3x and
# 5.6-6.3x with the same engine): CPU model, and the state-space lane path the engine picks (the same test
# as its Isa::detect: FMA with AVX-512F, else FMA with AVX2, else the baseline path).
host() {
  local model flags isa tpc
  model=$(grep -m1 '^model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2- | sed 's/^ *//')
  flags=" $(grep -m1 '^flags' /proc/cpuinfo 2>/dev/null | cut -d: -f2-) "
  isa=baseline
  if [[ $flags == *" fma "* && $flags == *" avx512f "* ]]; then isa=avx512
  elif [[ $flags == *" fma "* && $flags == *" avx2 "* ]]; then isa=avx2; fi
  tpc=$(lscpu 2>/dev/null | sed -n 's/^Thread(s) per core: *//p')
  echo "host: ${model:-unknown CPU} ($(uname -m)), $(nproc) CPUs${tpc:+, $tpc thread(s) per core}, engine lane path: $isa"
}

echo
echo "== bench-e3 on $(nproc) cores, best of $REPEAT (load average now: $(cut -d' ' -f1-3 /proc/loadavg))"
host
b_tps=0 b_tps_wall=0 b_cfg=""
for ((c = 0; c < ${#CONFIGS[@]}; c++)); do
  # shellcheck disable=SC2086
  bi=$(min ${base_int[$c]})
  # shellcheck disable=SC2086
  bw=$(min ${base_wall[$c]})
  tps=$(python3 -c "print($base_trials / $bi)")
  tps_wall=$(python3 -c "print($base_trials / $bw)")
  echo "baseline (NumPy, ${CONFIGS[c]}): $base_trials trials in ${bi}s in-process -> $(fmt "$tps") trials/s" \
    "(process wall ${bw}s incl. interpreter and imports -> $(fmt "$tps_wall") trials/s)"
  if python3 -c "import sys; sys.exit(0 if $tps > $b_tps else 1)"; then
    b_tps=$tps b_tps_wall=$tps_wall b_cfg=${CONFIGS[c]}
  fi
done
echo "baseline = the faster: $b_cfg"
if [ "$engine_ran" != 1 ]; then
  echo "engine: NOT RUN: $engine_why"
  echo "ratio: not available (engine not run)"
  exit 2
fi
ew=$(min "${eng_wall[@]}")
e_tps=$(python3 -c "print($eng_trials / $ew)")
echo "engine (ilc-sweep): $eng_trials trials in ${ew}s process wall -> $(fmt "$e_tps") trials/s"
if [ "$eng_trials" != "$base_trials" ]; then
  echo "WARNING: the engine recorded $eng_trials trials (curve rows), the baseline $base_trials: grids differ?"
fi
echo "ratio engine/baseline: $(ratio "$e_tps" "$b_tps")x (vs the faster baseline's in-process time)," \
  "$(ratio "$e_tps" "$b_tps_wall")x (vs its process wall time)"

echo
echo "== curves: engine vs baseline, joined on (lp1, ld1, lp2, ld2, trial)"
cmp_args=(--compare "$ENGINE_OUT" --out "$BASE_OUT")
[ -n "$COMPARE_SLICE" ] && cmp_args+=(--compare-slice "$COMPARE_SLICE")
if "$PY" benches/baseline_numpy.py "${cmp_args[@]}"; then
  echo "curves agree (max relative difference, floored at the trial-1 norm, <= 1e-9)"
else
  echo "FAIL: engine and baseline curves differ (or do not join); see above" >&2
  exit 1
fi
