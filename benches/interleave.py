#!/usr/bin/env python3
"""Interleaved A/B timing of `ilc-sweep run STUDY --fresh` for several binaries (or one binary under
several environments): each round runs every candidate once, in turn, so drift of this VM's speed hits
all of them alike. Prints the median and minimum process wall time and the median user + system CPU,
then, for every candidate after the first, the paired ratios: each round's wall (and CPU) divided by the
first candidate's in the same round. Their median, with a 95% bootstrap interval (fixed seed) and the
rounds it was faster in, resolves changes of a few percent that independent medians cannot on a host
whose speed drifts between rounds.

    python3 benches/interleave.py 15 old=/tmp/ilc_old new=target/release/ilc-sweep
    python3 benches/interleave.py 15 --study studies/bench-e3.toml a=target/release/ilc-sweep \
        b=MIMALLOC_ALLOW_THP=0:target/release/ilc-sweep

A candidate is LABEL=BINARY or LABEL=VAR=VALUE[,VAR=VALUE...]:BINARY. Results go to a temporary folder.
"""
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time


def parse(arg):
    label, spec = arg.split("=", 1) if "=" in arg else (arg, arg)
    env = dict(os.environ)
    if ":" in spec:
        assignments, binary = spec.rsplit(":", 1)
        for kv in assignments.split(","):
            key, _, value = kv.partition("=")
            env[key] = value
    else:
        binary = spec
    return label, binary, env


def main(argv):
    if len(argv) < 2 or not argv[0].isdigit():
        sys.exit(__doc__)
    rounds = int(argv.pop(0))
    study = "studies/bench-e3.toml"
    if argv and argv[0] == "--study":
        argv.pop(0)
        study = argv.pop(0)
    candidates = [parse(a) for a in argv]
    times = {label: ([], []) for label, _, _ in candidates}
    out = tempfile.mkdtemp(prefix="ilc-interleave-")
    try:
        for _ in range(rounds):
            for label, binary, env in candidates:
                start = time.perf_counter()
                child = subprocess.Popen(
                    [binary, "run", study, "--fresh", "--progress", "none", "--out", out + "/r"],
                    env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                _, status, usage = os.wait4(child.pid, 0)
                wall = time.perf_counter() - start
                if status != 0:
                    sys.exit(f"{label}: {binary} exited with status {status >> 8}")
                times[label][0].append(wall)
                times[label][1].append(usage.ru_utime + usage.ru_stime)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    for label, (wall, cpu) in times.items():
        print(f"{label:20s} wall median {statistics.median(wall):.4f} s  min {min(wall):.4f} s  "
              f"cpu median {statistics.median(cpu):.4f} s  ({rounds} runs)")
    first, (base_wall, base_cpu) = next(iter(times.items()))
    for label, (wall, cpu) in list(times.items())[1:]:
        parts = []
        for what, ours, theirs in (("wall", wall, base_wall), ("cpu", cpu, base_cpu)):
            ratios = [a / b for a, b in zip(ours, theirs)]
            lo, hi = bootstrap_median(ratios)
            faster = sum(r < 1 for r in ratios)
            parts.append(f"{what} {statistics.median(ratios):.3f} [{lo:.3f}, {hi:.3f}], "
                         f"faster in {faster}/{len(ratios)}")
        print(f"{label:20s} / {first}, paired: " + "; ".join(parts))


def bootstrap_median(values, resamples=2000, seed=1):
    """95% percentile-bootstrap interval of the median of `values` (a fixed seed: the same
    measurements print the same interval)."""
    rng = random.Random(seed)
    medians = sorted(
        statistics.median(rng.choices(values, k=len(values))) for _ in range(resamples))
    return medians[int(0.025 * resamples)], medians[int(0.975 * resamples) - 1]


if __name__ == "__main__":
    main(sys.argv[1:])
