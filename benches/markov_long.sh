#!/usr/bin/env bash
# A long impulse response on the FFT kernel: E3's Markov parameters at dt = 0.5 ms over 10 s (N = 20,001,
# from their closed form h_0 = 1, h_j = (1 - a) a^(j-1), a = e^(-2 dt)), written with the study to a temporary
# folder; 6 jobs (the fast law, K2 = 0.3, and five p-type gains, K2 = 0) x 20 trials. Prints what
# `ilc-sweep plan` predicts, then times the given binaries against each other with benches/interleave.py.
#
#   bash benches/markov_long.sh                                    # the release binary, 5 rounds
#   ROUNDS=7 bash benches/markov_long.sh old=/tmp/ilc_old new=target/release/ilc-sweep
#
# Environment: ROUNDS (default 5). Arguments: LABEL=BINARY candidates as for interleave.py (default:
# new=target/release/ilc-sweep, built first).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
python3 - "$dir" <<'PY'
import math, sys
d = sys.argv[1]
dt = 5e-4
a = math.exp(-2 * dt)
rows = ["t,h"] + [f"{j * dt!r},{(1.0 if j == 0 else (1 - a) * a ** (j - 1))!r}" for j in range(20001)]
open(f"{d}/e3-long.csv", "w").write("\n".join(rows) + "\n")
open(f"{d}/markov-long.toml", "w").write('''[study]
name = "markov-long"
seed = 1

[sampling]
dt = 0.0005
samples = 20001

[[plants]]
name = "e3-measured"
kind = "markov"
dt = 0.0005
path = "e3-long.csv"

[[references]]
name = "sin5t"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }

[[laws]]
law = "p-type"
gains.lp1 = { linspace = [0.1, 0.5, 5] }

[run]
max_trials = 20
stop_on_tolerance = false
tolerance = 1e-9
''')
PY
if [ $# -eq 0 ]; then
  cargo build --release --quiet --bin ilc-sweep
  set -- "new=$root/target/release/ilc-sweep"
fi
first=${1#*=}
first=${first##*:}
"$first" plan "$dir/markov-long.toml" | grep -E "run time|memory"
python3 benches/interleave.py "${ROUNDS:-5}" --study "$dir/markov-long.toml" "$@"
