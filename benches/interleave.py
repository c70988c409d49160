#!/usr/bin/env python3
"""Interleaved A/B timing of `ilc-sweep run STUDY --fresh` for several binaries (or one binary under
several environments): each round runs every candidate once, in turn, so drift of this VM's speed hits
all of them alike. Prints the median and minimum process wall time and the median user + system CPU.

    python3 benches/interleave.py 15 old=/tmp/ilc_old new=target/release/ilc-sweep
    python3 benches/interleave.py 15 --study studies/bench-e3.toml a=target/release/ilc-sweep \
        b=MIMALLOC_ALLOW_THP=0:target/release/ilc-sweep

A candidate is LABEL=BINARY or LABEL=VAR=VALUE[,VAR=VALUE...]:BINARY. Results go to a temporary folder.
"""
import os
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


if __name__ == "__main__":
    main(sys.argv[1:])
