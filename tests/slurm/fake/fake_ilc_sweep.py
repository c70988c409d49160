"""Stand-in for ilc-sweep (see the ilc-sweep shim beside this file). Not the engine: a study is `jobs = K`,
job j has key job-jjj and a value that depends only on j; shard I of N owns the jobs with j % N == I.
Each job is committed as its own Parquet part (written to a dot-file, then renamed), so concurrent shards
and resumed runs behave like the real commit protocol would at the level e2e.sh looks at."""
import glob, json, os, random, signal, subprocess, sys, time

import pyarrow as pa
import pyarrow.parquet as pq


def study_of(path):
    cfg = {}
    for line in open(path):
        line = line.split("#")[0].strip()
        if "=" in line:
            k, v = (x.strip() for x in line.split("=", 1))
            cfg[k] = float(v) if "." in v else int(v)
    return cfg


def flags(argv, known):
    pos, opt = [], {}
    i = 0
    while i < len(argv):
        if argv[i] in known:
            opt[argv[i]] = argv[i + 1]
            i += 2
        elif argv[i] == "--help":
            opt["--help"] = True
            i += 1
        else:
            pos.append(argv[i])
            i += 1
    return pos, opt


def committed(out):
    keys = []
    for f in glob.glob(os.path.join(out, "jobs", "*.parquet")):
        keys += pq.read_table(f, columns=["job_key"]).column("job_key").to_pylist()
    return keys


stop = False


def on_usr1(*_):
    global stop
    stop = True


def run(argv):
    pos, opt = flags(argv, {"--shard", "--out", "--threads"})
    if "--help" in opt:
        print("Usage: ilc-sweep run [OPTIONS] --out <DIR> <STUDY>\n  --shard <I/N>\n  --out <DIR>\n  --threads <T>")
        return 0
    cfg = study_of(pos[0])
    out = opt["--out"]
    i, n = (int(x) for x in opt.get("--shard", "0/1").split("/"))
    signal.signal(signal.SIGUSR1, on_usr1)
    signal.signal(signal.SIGTERM, on_usr1)
    os.makedirs(os.path.join(out, "jobs"), exist_ok=True)
    with open(os.path.join(out, "study.json"), "w") as f:
        json.dump({"study": os.path.abspath(pos[0])}, f)
    done = set(committed(out))
    todo = [j for j in range(cfg["jobs"]) if j % n == i and f"job-{j:03}" not in done]
    print(f"fake run: shard {i}/{n}: {len(todo)} to do, {len(done)} already committed in the folder", flush=True)
    for j in todo:
        if stop:
            print(f"fake run: signalled: committed up to job {j}, exiting", flush=True)
            return 0
        time.sleep(cfg["seconds"])
        key = f"job-{j:03}"
        value = j * 0.5 + 1.0 / (j + 1)
        if os.environ.get("FAKE_PERTURB") and n > 1 and j == 5:
            value += 1e-12  # lets the harness prove that its comparison catches a difference
        t = pa.table({"job_key": [key], "value": [value], "wall_us": [random.randint(1, 10**6)]})
        final = os.path.join(out, "jobs", f"part-{key}-{os.getpid()}.parquet")
        tmp = os.path.join(out, "jobs", f".{os.path.basename(final)}.tmp")
        pq.write_table(t, tmp)
        os.rename(tmp, final)
    return 0


def slurm(argv):
    pos, opt = flags(argv, {"--shards", "--out", "--cpus-per-task", "--time", "--throttle"})
    if "--help" in opt:
        print("Usage: ilc-sweep slurm [OPTIONS] --shards <N> --out <DIR> <STUDY>\n  --shards\n  --out\n  --cpus-per-task")
        return 0
    cmd = [os.environ["ILC_WRITE_SBATCH"], os.path.abspath(pos[0]), os.path.abspath(opt["--out"]),
           os.path.abspath(sys.argv[0]).replace("fake_ilc_sweep.py", "ilc-sweep"), opt["--shards"],
           "--max-array-size", "cluster", "--cpus-per-task", opt.get("--cpus-per-task", "1")]
    for f in ("--time", "--throttle"):
        if f in opt:
            cmd += [f, opt[f]]
    return subprocess.call(cmd)


def plan_and_keys(out):
    rec = json.load(open(os.path.join(out, "_slurm", "options.json")))["options"]
    cfg = study_of(rec["study"])
    n = rec["shards"]
    planned = {f"job-{j:03}": j % n for j in range(cfg["jobs"])}
    return rec, n, planned, committed(out)


def collect(argv):
    pos, opt = flags(argv, set())
    if "--help" in opt:
        print("Usage: ilc-sweep collect <DIR>")
        return 0
    out = pos[0]
    rec, n, planned, keys = plan_and_keys(out)
    dups = len(keys) - len(set(keys))
    missing = sorted({s for k, s in planned.items() if k not in set(keys)})
    print(f"fake collect: {len(set(keys) & planned.keys())}/{len(planned)} jobs, {dups} duplicates, missing shards {missing}")
    if dups or missing:
        if missing:
            subprocess.call([os.environ["ILC_WRITE_SBATCH"], rec["study"], rec["out_dir"], rec["binary"], str(n),
                             "--max-array-size", str(rec["max_array_size"][0]),
                             "--resubmit", ",".join(map(str, missing))])
        return 3
    open(os.path.join(out, "_SUCCESS"), "w").close()
    return 0


def status(argv):
    pos, opt = flags(argv, set())
    if "--help" in opt:
        print("Usage: ilc-sweep status <DIR>")
        return 0
    _, n, planned, keys = plan_and_keys(pos[0])
    for s in range(n):
        mine = [k for k, v in planned.items() if v == s]
        print(f"shard {s}: {sum(k in set(keys) for k in mine)}/{len(mine)}")
    return 0


if __name__ == "__main__":
    sub = sys.argv[1] if len(sys.argv) > 1 else ""
    cmds = {"run": run, "slurm": slurm, "collect": collect, "status": status}
    if sub not in cmds:
        print(f"fake ilc-sweep: unknown subcommand {sub!r}", file=sys.stderr)
        sys.exit(2)
    sys.exit(cmds[sub](sys.argv[2:]))
