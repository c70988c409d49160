#!/usr/bin/env bash
# The whole ilc-sweep test suite, from a fresh checkout: installs what the tests need (a Python venv for the
# Parquet reader tests, the notebook and the NumPy baseline check), checks formatting and lints, then runs every
# Rust test (unit, property, snapshot, end-to-end, localhost-Slurm) and the doc tests. `.ci/run` calls exactly this script.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD

echo "== formatting"
cargo fmt --all -- --check

# Lints as errors, every target (tests, benches, examples): a lint in test code went unnoticed
# for a session while only a warm local cache was asked.
echo "== lints (clippy --all-targets, warnings are errors)"
cargo clippy --workspace --all-targets --quiet -- -D warnings

echo "== python venv (.venv) for reader tests"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check -r tests/python-requirements.txt
export ILC_PYTHON="$root/.venv/bin/python"

echo "== NumPy baseline self-check (benches/baseline_numpy.py against its own time-domain recursion)"
"$ILC_PYTHON" benches/baseline_numpy.py --self-check --jobs-slice 200 --no-write

# Property tests draw their cases from this seed, so a run of the suite is reproducible (CI included); saved
# regressions (*.proptest-regressions) replay first. Another seed explores other cases:
#   PROPTEST_RNG_SEED=$RANDOM bash scripts/test-all.sh      (plain `cargo test` draws a fresh seed every run)
export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261214}"
echo "== property-test seed: PROPTEST_RNG_SEED=$PROPTEST_RNG_SEED"

echo "== doc tests"
cargo test --workspace --doc --quiet

# The API docs as errors: a broken intra-doc link or a malformed doc comment fails the suite.
echo "== API docs (cargo doc, warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --quiet

echo "== all tests (nextest)"
cargo nextest run --workspace --profile ci
