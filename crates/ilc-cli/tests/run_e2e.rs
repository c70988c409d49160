//! End-to-end tests of `ilc-sweep run` through the binary: row counts and contents of the
//! three tables, resume, determinism across thread counts, batch sizes and shard splits,
//! interrupts (SIGINT, SIGTERM), crashes (SIGKILL at random times), stray files in the
//! folder, `--fresh`, and bad command lines.
//!
//! Tables are read back with `ilc_store::ResultsReader` and compared after sorting by key, on
//! every column but `wall_us` (a measurement). Values are compared by their exact `Debug`
//! text, so "equal" means bit-equal floats (and NaN equals NaN).
//!
//! Fixtures: `fixtures/small.toml` (66 jobs, all three tables, perturbed replicates,
//! converging and diverging jobs) and `fixtures/big.toml` (15,200 short jobs, several engine
//! chunks, a few seconds on two cores) for the interrupt and crash tests.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use assert_cmd::Command;
use ilc_engine::{EngineOptions, Executor};
use ilc_store::{read_manifest, CurveRows, JobRow, ResultsReader, SignalRows, Table};
use ilc_study::Study;

const BIN: &str = env!("CARGO_BIN_EXE_ilc-sweep");

const SLURM_VARS: [&str; 4] = [
    "SLURM_ARRAY_TASK_ID",
    "SLURM_ARRAY_TASK_COUNT",
    "SLURM_ARRAY_TASK_MIN",
    "SLURM_ARRAY_TASK_MAX",
];

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn small() -> PathBuf {
    fixture("small.toml")
}

/// `big.toml` with longer trials, so that the interrupt and crash tests still find the run going
/// after its first commit: N = 161 instead of 21 under the test profile (the binary then runs the
/// fixture's N = 21 in about 0.2 s on two cores, and the N = 161 copy in about 1.2 s), N = 481 under
/// an optimised build (`cargo test --release`: about 2 s). The job count and every table's row count
/// stay those of the fixture.
fn big() -> PathBuf {
    static COPY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    COPY.get_or_init(|| {
        let text = std::fs::read_to_string(fixture("big.toml")).unwrap();
        let (horizon, n) = if cfg!(debug_assertions) {
            ("8.0", 161)
        } else {
            ("24.0", 481)
        };
        let slower = text.replace(
            "horizon = 1.0     # N = 21",
            &format!("horizon = {horizon}     # N = {n}"),
        );
        assert_ne!(
            slower, text,
            "big.toml's horizon line changed; update big()"
        );
        // One file per test process (nextest runs tests in parallel processes).
        let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("big-n{n}-{}.toml", std::process::id()));
        std::fs::write(&path, slower).unwrap();
        path
    })
    .clone()
}

/// Jobs of `small.toml`: 3 plant cases (regular, arm with kappa 7 and 9) x 11 gain points
/// (fast 2 x 2, p-type 5, pd-type 2) x 2 replicates.
const SMALL_JOBS: usize = 66;
/// Samples per trial of both fixtures: horizon 1.0 / dt 0.05 + 1.
const N_SAMPLES: usize = 21;
/// `output.signal_trials` of `small.toml`.
const SMALL_SIGNAL_TRIALS: [u32; 3] = [1, 3, 10];
/// Jobs of `big.toml`: 12,000 p-type points + 400 x 2 x 2 x 2 fast points.
const BIG_JOBS: usize = 15_200;

fn cli() -> Command {
    let mut c = Command::new(BIN);
    for v in SLURM_VARS {
        c.env_remove(v);
    }
    c
}

/// What a finished `ilc-sweep` process said.
struct Ran {
    code: i32,
    stderr: String,
}

/// `ilc-sweep run STUDY --out OUT --progress none EXTRA...`, waiting for it. Never a panic.
fn run(study: &Path, out: &Path, extra: &[&str]) -> Ran {
    let o = cli()
        .arg("run")
        .arg(study)
        .arg("--out")
        .arg(out)
        .args(if extra.contains(&"--progress") {
            &[][..]
        } else {
            &["--progress", "none"][..]
        })
        .args(extra)
        .output()
        .expect("ilc-sweep starts");
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        !stderr.contains("panicked"),
        "ilc-sweep panicked (args {extra:?}):\n{stderr}"
    );
    Ran {
        code: o.status.code().unwrap_or(-1),
        stderr,
    }
}

/// [`run`], which must exit 0.
fn run_ok(study: &Path, out: &Path, extra: &[&str]) -> String {
    let r = run(study, out, extra);
    assert_eq!(r.code, 0, "ilc-sweep run {extra:?} failed:\n{}", r.stderr);
    r.stderr
}

/// `ilc-sweep run` in the background (for signals).
fn spawn(study: &Path, out: &Path, extra: &[&str]) -> Child {
    let mut c = std::process::Command::new(BIN);
    for v in SLURM_VARS {
        c.env_remove(v);
    }
    c.arg("run")
        .arg(study)
        .arg("--out")
        .arg(out)
        .args(["--progress", "none"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("ilc-sweep starts")
}

/// Send `signal` (a `kill -s` name) to `child`.
fn signal(child: &Child, signal: &str) {
    let ok = std::process::Command::new("kill")
        .args(["-s", signal, &child.id().to_string()])
        .status()
        .expect("kill runs")
        .success();
    assert!(ok, "kill -s {signal} {} failed", child.id());
}

/// The generation of `out`'s manifest (0 when there is none yet).
fn generation(out: &Path) -> u64 {
    read_manifest(out)
        .ok()
        .flatten()
        .map_or(0, |m| m.generation)
}

/// Waits until `child` has committed at least one job to `out` in a commit newer than
/// generation `after`; panics if `child` exits first. Returns the time waited.
fn wait_for_commit(child: &mut Child, out: &Path, after: u64) -> Duration {
    let start = Instant::now();
    loop {
        if let Ok(Some(m)) = read_manifest(out) {
            if m.committed_jobs > 0 && m.generation > after {
                return start.elapsed();
            }
        }
        if let Some(status) = child.try_wait().expect("try_wait") {
            panic!("ilc-sweep exited ({status}) before committing");
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no commit within 120 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Waits (up to 10 s) until signal number `signo`, sent to `child` with `kill`, is no longer
/// pending for the process (Linux: the `ShdPnd` mask of `/proc/PID/status`).
fn wait_until_delivered(child: &Child, signo: u32) {
    let path = format!("/proc/{}/status", child.id());
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(10) {
        let Ok(status) = std::fs::read_to_string(&path) else {
            return;
        };
        let pending = status
            .lines()
            .find_map(|l| l.strip_prefix("ShdPnd:"))
            .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
            .unwrap_or(0);
        if pending & (1 << (signo - 1)) == 0 {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("signal {signo} still pending after 10 s");
}

/// The committed contents of a results folder, keyed for comparison. `wall_us` is zeroed.
#[derive(Debug, Default)]
struct Tables {
    jobs: BTreeMap<u128, JobRow>,
    curves: BTreeMap<u128, CurveRows>,
    signals: BTreeMap<(u128, u32), SignalRows>,
}

/// Reads every committed row of `dir`; panics on a duplicate (a job, a job's curve, or a
/// (job, trial) of signals occurring twice) or on row counts disagreeing with the manifest.
fn read_tables(dir: &Path) -> Tables {
    let reader = ResultsReader::open(dir)
        .unwrap_or_else(|e| panic!("cannot open results in {}: {e}", dir.display()));
    let mut t = Tables::default();
    for row in reader.jobs() {
        let mut row = row.expect("jobs row reads");
        row.wall_us = 0;
        let key = row.job_key;
        assert!(
            t.jobs.insert(key, row).is_none(),
            "job {key:032x} is in the jobs table twice"
        );
    }
    for c in reader.curves() {
        let c = c.expect("curves rows read");
        let key = c.job_key;
        assert!(
            t.curves.insert(key, c).is_none(),
            "job {key:032x} has two curves"
        );
    }
    for s in reader.signals() {
        let s = s.expect("signals rows read");
        let k = (s.job_key, s.trial);
        assert!(
            t.signals.insert(k, s).is_none(),
            "signals of job {:032x} trial {} occur twice",
            k.0,
            k.1
        );
    }
    let m = reader.manifest();
    assert_eq!(m.committed_jobs, t.jobs.len() as u64, "manifest job count");
    assert_eq!(
        m.rows(Table::Jobs),
        t.jobs.len() as u64,
        "manifest jobs rows"
    );
    let curve_rows: u64 = t.curves.values().map(|c| u64::from(c.trials)).sum();
    assert_eq!(m.rows(Table::Curves), curve_rows, "manifest curves rows");
    let signal_rows: u64 = t.signals.values().map(|s| s.t.len() as u64).sum();
    assert_eq!(m.rows(Table::Signals), signal_rows, "manifest signals rows");
    t
}

/// Asserts two maps hold the same keys and bit-identical values.
fn assert_map_eq<K: Ord + Debug, V: Debug>(
    got: &BTreeMap<K, V>,
    want: &BTreeMap<K, V>,
    what: &str,
) {
    let missing: Vec<&K> = want.keys().filter(|k| !got.contains_key(k)).collect();
    let extra: Vec<&K> = got.keys().filter(|k| !want.contains_key(k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "{what}: {} rows vs {} expected; {} missing (first {:?}), {} extra (first {:?})",
        got.len(),
        want.len(),
        missing.len(),
        missing.first(),
        extra.len(),
        extra.first()
    );
    assert_subset_map(got, want, what);
}

/// Asserts every entry of `got` is in `want` with a bit-identical value.
fn assert_subset_map<K: Ord + Debug, V: Debug>(
    got: &BTreeMap<K, V>,
    want: &BTreeMap<K, V>,
    what: &str,
) {
    for (k, v) in got {
        let w = want
            .get(k)
            .unwrap_or_else(|| panic!("{what}: {k:?} is not in the reference"));
        let (a, b) = (format!("{v:?}"), format!("{w:?}"));
        assert!(a == b, "{what}: row {k:?} differs\n got: {a}\nwant: {b}");
    }
}

/// Same keys and values in all three tables.
fn assert_tables_eq(got: &Tables, want: &Tables, what: &str) {
    assert_map_eq(&got.jobs, &want.jobs, &format!("{what}: jobs"));
    assert_map_eq(&got.curves, &want.curves, &format!("{what}: curves"));
    assert_map_eq(&got.signals, &want.signals, &format!("{what}: signals"));
}

/// `got` is a part of `want`: every row it holds is the reference's row, and every job it
/// holds is whole (its curve and signals are there too, no row of a job that is not).
fn assert_tables_subset(got: &Tables, want: &Tables, what: &str) {
    assert_subset_map(&got.jobs, &want.jobs, &format!("{what}: jobs"));
    assert_subset_map(&got.curves, &want.curves, &format!("{what}: curves"));
    assert_subset_map(&got.signals, &want.signals, &format!("{what}: signals"));
    for key in got.jobs.keys() {
        assert_eq!(
            got.curves.contains_key(key),
            want.curves.contains_key(key),
            "{what}: job {key:032x} committed without its curve"
        );
        let n = |t: &Tables| t.signals.range((*key, 0)..=(*key, u32::MAX)).count();
        assert_eq!(
            n(got),
            n(want),
            "{what}: job {key:032x} committed without all its signals"
        );
    }
    for key in got.curves.keys() {
        assert!(
            got.jobs.contains_key(key),
            "{what}: curve of job {key:032x} committed without its jobs row"
        );
    }
    for (key, trial) in got.signals.keys() {
        assert!(
            got.jobs.contains_key(key),
            "{what}: signals of job {key:032x} trial {trial} committed without its jobs row"
        );
    }
}

/// The table folders hold exactly the committed part files and the staging folder is empty:
/// crash leftovers and stray files are gone.
fn assert_only_committed_files(dir: &Path) {
    let m = read_manifest(dir).unwrap().expect("a manifest");
    for table in Table::ALL {
        let listed: BTreeSet<String> = m.parts(table).iter().map(|p| p.file.clone()).collect();
        let present: BTreeSet<String> = std::fs::read_dir(dir.join(table.name()))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(present, listed, "files in {}/", table.name());
    }
    let staging = dir.join("_staging");
    if staging.exists() {
        let left: Vec<_> = std::fs::read_dir(&staging).unwrap().collect();
        assert!(left.is_empty(), "staging folder not empty: {left:?}");
    }
}

/// Files under `dir` that are not committed parts, the manifest or the staging folder (what a
/// crash leaves behind).
fn leftovers(dir: &Path) -> Vec<PathBuf> {
    let listed: BTreeSet<String> = read_manifest(dir)
        .ok()
        .flatten()
        .map(|m| {
            Table::ALL
                .iter()
                .flat_map(|t| m.parts(*t).iter().map(|p| p.file.clone()))
                .collect()
        })
        .unwrap_or_default();
    let mut out = Vec::new();
    for sub in ["jobs", "curves", "signals", "_staging"] {
        if let Ok(rd) = std::fs::read_dir(dir.join(sub)) {
            for e in rd {
                let e = e.unwrap();
                let name = e.file_name().to_string_lossy().into_owned();
                if sub == "_staging" || !listed.contains(&name) {
                    out.push(e.path());
                }
            }
        }
    }
    out
}

/// Planned job keys of a study (the planner's own account of what the table must hold).
fn planned_keys(study: &Path) -> BTreeSet<u128> {
    let s = ilc_study::Study::from_file(study).expect("fixture study is valid");
    s.jobs().map(|j| j.key.0).collect()
}

/// Every job of `small.toml` is complete and coherent: a curve with one row per trial run, and
/// the signals of exactly the selected trials it reached, N samples each on the time grid.
fn assert_small_rows_coherent(t: &Tables) {
    for (key, job) in &t.jobs {
        let curve = t
            .curves
            .get(key)
            .unwrap_or_else(|| panic!("job {key:032x} has no curve"));
        assert_eq!(curve.trials, job.trials_run, "curve rows of {key:032x}");
        let trials: Vec<u32> = t
            .signals
            .range((*key, 0)..=(*key, u32::MAX))
            .map(|(k, _)| k.1)
            .collect();
        let expected: Vec<u32> = SMALL_SIGNAL_TRIALS
            .into_iter()
            .filter(|&k| k <= job.trials_run)
            .collect();
        assert_eq!(trials, expected, "signal trials of {key:032x}");
        for trial in trials {
            let s = &t.signals[&(*key, trial)];
            assert_eq!(s.t.len(), N_SAMPLES, "samples of {key:032x} trial {trial}");
            for (i, ti) in s.t.iter().enumerate() {
                assert!((ti - i as f64 * 0.05).abs() < 1e-12, "t[{i}] = {ti}");
                // The reference is sin(5 t) in every recorded trial; e = yd - y.
                let yd = (5.0 * ti).sin();
                assert!(
                    (s.yd[i] - yd).abs() < 1e-9,
                    "yd of {key:032x} trial {trial} t = {ti}: {} vs sin(5t) = {yd}",
                    s.yd[i]
                );
                let scale = 1.0 + s.y[i].abs();
                assert!(
                    (s.e[i] - (s.yd[i] - s.y[i])).abs() < 1e-12 * scale,
                    "e != yd - y"
                );
                if trial == 1 {
                    assert_eq!(s.u[i], 0.0, "u of trial 1 is the initial input 0");
                }
            }
            // The curve's norms of this trial, recomputed from the recorded error signal
            // (ilc-math.md section 4, Riemann sum over the N samples): the two tables agree.
            let dt = 0.05;
            let e: Vec<f64> = s.e.iter().map(|x| x.abs()).collect();
            let lp = |p: f64| (e.iter().map(|x| x.powf(p)).sum::<f64>() * dt).powf(1.0 / p);
            let sup = e.iter().fold(0.0f64, |a, &b| a.max(b));
            let lambda2 = e
                .iter()
                .zip(&s.t)
                .fold(0.0f64, |a, (&x, &ti)| a.max((-2.0 * ti).exp() * x));
            let want = [lp(1.0), lp(2.0), sup, lp(3.5), lambda2];
            let got = curve.trial(trial, 5).expect("curve has the trial");
            for (k, (g, w)) in got.iter().zip(want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-9 * w.abs().max(1e-300),
                    "norm {k} of {key:032x} trial {trial}: curve {g}, from signals {w}"
                );
            }
        }
    }
}

#[test]
fn run_writes_expected_rows_and_rerun_resumes_without_duplicates() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("res");
    let first = run_ok(&small(), &out, &[]);
    assert!(
        first.contains(&format!(
            "{SMALL_JOBS} jobs, 0 already committed, {SMALL_JOBS} to run"
        )),
        "{first}"
    );
    let t = read_tables(&out);

    // jobs: exactly the planned keys, one row each.
    let keys: BTreeSet<u128> = t.jobs.keys().copied().collect();
    assert_eq!(keys.len(), SMALL_JOBS);
    assert_eq!(keys, planned_keys(&small()));
    // curves: one row per trial run (sum of trials_run); signals: selected trials x N.
    let trials: u64 = t.jobs.values().map(|j| u64::from(j.trials_run)).sum();
    let curve_rows: u64 = t.curves.values().map(|c| u64::from(c.trials)).sum();
    assert_eq!(curve_rows, trials);
    let selected: usize = t
        .jobs
        .values()
        .map(|j| {
            SMALL_SIGNAL_TRIALS
                .iter()
                .filter(|&&k| k <= j.trials_run)
                .count()
        })
        .sum();
    let signal_rows: usize = t.signals.values().map(|s| s.t.len()).sum();
    assert_eq!(signal_rows, selected * N_SAMPLES);
    assert_small_rows_coherent(&t);

    // The fixture exercises what it claims to: early stops, divergence, full-length jobs, and
    // jobs stopping before the last selected signal trial.
    let j: Vec<&JobRow> = t.jobs.values().collect();
    assert!(j.iter().any(|r| r.converged), "no job converged");
    assert!(j.iter().any(|r| r.diverged), "no job diverged");
    assert!(
        j.iter().any(|r| r.trials_run == 12),
        "no job ran all trials"
    );
    assert!(
        j.iter().any(|r| r.trials_run < 10),
        "every job reached trial 10"
    );
    // Column values as documented: names, sampling, gains null where the law lacks them.
    for r in &j {
        assert_eq!(r.study, "e2e-small");
        assert_eq!(r.reference, "sin5t");
        assert_eq!(r.n_samples as usize, N_SAMPLES);
        assert_eq!(r.dt, 0.05);
        assert_eq!(r.final_err.len(), 5, "norms l1, l2, linf, lp_3_5, lambda_2");
        assert!(r.error.is_none(), "job failed: {:?}", r.error);
        let has = [r.lp1, r.ld1, r.lp2, r.ld2, r.lp, r.ld].map(|g| g.is_some());
        let want = match r.law.as_str() {
            "fast" => [true, true, true, true, false, false],
            "p-type" => [true, false, false, false, false, false],
            "pd-type" => [false, false, false, false, true, true],
            other => panic!("unexpected law {other}"),
        };
        assert_eq!(has, want, "gain columns of a {} row", r.law);
        // stop_on_tolerance = true: converged jobs stop with termination `tolerance`.
        assert_eq!(r.converged, r.termination == "tolerance", "{r:?}");
        assert_eq!(r.diverged, r.termination.starts_with("diverged_"), "{r:?}");
        if !r.converged && !r.diverged {
            assert_eq!((r.termination.as_str(), r.trials_run), ("max_trials", 12));
        }
        if r.converged {
            // stop_on_tolerance = true: a converged job stops at its first trial under tolerance.
            assert_eq!(r.trials_to_tol, Some(r.trials_run), "{r:?}");
        }
    }
    let plants: BTreeSet<&str> = j.iter().map(|r| r.plant.as_str()).collect();
    assert_eq!(plants.len(), 3, "plant labels {plants:?}");
    let per_law = |law: &str| j.iter().filter(|r| r.law == law).count();
    assert_eq!(
        (per_law("fast"), per_law("p-type"), per_law("pd-type")),
        (24, 30, 12)
    );

    // Rerun: everything is committed, nothing runs, nothing is duplicated.
    let parts_before = read_manifest(&out).unwrap().unwrap();
    let second = run_ok(&small(), &out, &[]);
    assert!(
        second.contains(&format!(
            "{SMALL_JOBS} jobs, {SMALL_JOBS} already committed, 0 to run"
        )),
        "{second}"
    );
    assert!(second.contains("0 jobs in"), "{second}");
    let again = read_tables(&out);
    assert_tables_eq(&again, &t, "after rerun");
    let parts_after = read_manifest(&out).unwrap().unwrap();
    for table in Table::ALL {
        assert_eq!(
            parts_after.parts(table),
            parts_before.parts(table),
            "rerun rewrote {table} parts"
        );
    }
    assert_only_committed_files(&out);
}

#[test]
fn results_do_not_depend_on_threads_or_batch_size() {
    let tmp = tempfile::tempdir().unwrap();
    let variants: [&[&str]; 4] = [
        &["--threads", "1"],
        &["--threads", "2"],
        &["--threads", "2", "--batch-jobs", "1"],
        &["--threads", "1", "--batch-jobs", "5"],
    ];
    let mut reference: Option<Tables> = None;
    for (i, args) in variants.iter().enumerate() {
        let out = tmp.path().join(format!("v{i}"));
        run_ok(&small(), &out, args);
        let t = read_tables(&out);
        assert_eq!(t.jobs.len(), SMALL_JOBS);
        match &reference {
            None => reference = Some(t),
            Some(r) => assert_tables_eq(&t, r, &format!("{args:?} vs --threads 1")),
        }
    }
}

#[test]
fn union_of_shards_equals_the_unsharded_run() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole");
    run_ok(&small(), &whole, &["--threads", "2"]);
    let reference = read_tables(&whole);

    // Shards one after another into ONE folder (the folder lock forbids concurrent writers):
    // each run resumes the folder the previous shard left.
    let shared = tmp.path().join("shared");
    let mut shard_sizes = Vec::new();
    for i in 0..3 {
        let shard = format!("{i}/3");
        let err = run_ok(&small(), &shared, &["--shard", &shard, "--threads", "1"]);
        // "study e2e-small shard i/3: <n> jobs, 0 already committed, <n> to run"
        let head = format!("shard {shard}: ");
        let line = err
            .lines()
            .find(|l| l.contains(&head))
            .unwrap_or_else(|| panic!("no start line for shard {shard}:\n{err}"));
        let n: usize = line
            .split(&head)
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!(
            line.contains(&format!("{n} jobs, 0 already committed, {n} to run")),
            "shard {shard} in a folder holding only other shards' jobs: {line}"
        );
        shard_sizes.push(n);
    }
    assert_eq!(shard_sizes.iter().sum::<usize>(), SMALL_JOBS);
    assert!(shard_sizes.iter().all(|&n| n > 0), "{shard_sizes:?}");
    assert_tables_eq(
        &read_tables(&shared),
        &reference,
        "shards 0..3 in one folder",
    );
    assert_only_committed_files(&shared);
    // Rerunning a finished shard runs nothing.
    let again = run_ok(&small(), &shared, &["--shard", "1/3"]);
    let n1 = shard_sizes[1];
    assert!(
        again.contains(&format!("{n1} jobs, {n1} already committed, 0 to run")),
        "{again}"
    );
    assert_tables_eq(
        &read_tables(&shared),
        &reference,
        "after rerunning shard 1/3",
    );

    // Shards into separate folders: disjoint, and together the whole run.
    let mut union = Tables::default();
    for (i, &size) in shard_sizes.iter().enumerate() {
        let out = tmp.path().join(format!("s{i}"));
        run_ok(&small(), &out, &["--shard", &format!("{i}/3")]);
        let t = read_tables(&out);
        assert_eq!(t.jobs.len(), size);
        assert!(
            t.jobs.keys().all(|k| k % 3 == i as u128),
            "shard {i}/3 keys"
        );
        assert_tables_subset(&t, &reference, &format!("shard {i}/3"));
        union.jobs.extend(t.jobs);
        union.curves.extend(t.curves);
        union.signals.extend(t.signals);
    }
    assert_tables_eq(&union, &reference, "union of separate shard folders");
}

/// An uninterrupted run of `big.toml` (the reference of the interrupt and crash tests).
fn big_reference(tmp: &Path) -> Tables {
    let out = tmp.join("reference");
    run_ok(&big(), &out, &["--threads", "2"]);
    let t = read_tables(&out);
    assert_eq!(t.jobs.len(), BIG_JOBS);
    assert_eq!(t.curves.len(), BIG_JOBS);
    t
}

fn interrupt_then_resume(reference: &Tables, out: &Path, sig: &str) {
    let mut child = spawn(&big(), out, &["--commit-every", "0.2", "--threads", "2"]);
    let waited = wait_for_commit(&mut child, out, 0);
    // A second run into the folder is refused while this one holds the lock (exit 74).
    let second = run(&big(), out, &[]);
    assert_eq!(second.code, 74, "{}", second.stderr);
    assert!(
        second.stderr.contains("locked by a running ilc-sweep"),
        "{}",
        second.stderr
    );
    assert!(
        second.stderr.contains(&format!("pid {}", child.id())),
        "{}",
        second.stderr
    );
    signal(&child, sig);
    let stopped_at = Instant::now();
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    eprintln!(
        "SIG{sig}: first commit after {waited:?}, exit {:?} {:?} after the signal",
        o.status.code(),
        stopped_at.elapsed()
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        o.status.code(),
        Some(3),
        "exit code after SIG{sig}:\n{stderr}"
    );
    assert!(stderr.contains("interrupted"), "{stderr}");

    // What was committed is readable, whole, and the reference's rows.
    let part = read_tables(out);
    let done = part.jobs.len();
    assert!(
        0 < done && done < BIG_JOBS,
        "SIG{sig}: {done} of {BIG_JOBS} jobs committed; expected a proper part"
    );
    assert_tables_subset(&part, reference, &format!("after SIG{sig}"));

    // Rerun: resumes exactly the committed jobs and completes.
    let err = run_ok(&big(), out, &["--threads", "2"]);
    assert!(
        err.contains(&format!(
            "{BIG_JOBS} jobs, {done} already committed, {} to run",
            BIG_JOBS - done
        )),
        "{err}"
    );
    assert_tables_eq(
        &read_tables(out),
        reference,
        &format!("resumed after SIG{sig}"),
    );
    assert_only_committed_files(out);
}

/// The number of jobs before the last chunk of a `--threads 2` run of `study`: the engine's own
/// cut ([`Executor::chunks`], which depends only on the plan and the options, as the CLI sets
/// them), so the test needs no assumption about chunk sizes (they follow the estimated work,
/// which differs between the debug and the release fixture).
fn jobs_before_last_chunk(study: &Path) -> usize {
    let study = Study::from_file(study).expect("the fixture loads");
    let exec = Executor::new(
        &study,
        EngineOptions {
            threads: 2,
            ..EngineOptions::default()
        },
    )
    .expect("an executor");
    let sizes: Vec<usize> = exec
        .chunks(study.jobs(), |_| false)
        .map(|c| c.len())
        .collect();
    assert_eq!(sizes.iter().sum::<usize>(), BIG_JOBS);
    assert!(
        sizes.len() >= 3,
        "chunks {sizes:?}: too few to interrupt the last one"
    );
    BIG_JOBS - sizes[sizes.len() - 1]
}

/// SIGINT while the engine runs its last chunk: that chunk is finished, so the run is complete
/// and exits 0, not 3 ("interrupted, rerun to resume"). With a commit after every chunk, the
/// commit of the jobs before the last chunk comes after the engine took that chunk (it runs one
/// chunk ahead of the commits), so the signal is sent once that commit is seen.
fn interrupt_during_last_chunk(reference: &Tables, out: &Path) {
    let before_last = jobs_before_last_chunk(&big());
    let mut child = spawn(
        &big(),
        out,
        &["--commit-every", "0.000001", "--threads", "2"],
    );
    let start = Instant::now();
    let seen = loop {
        let done = read_manifest(out)
            .ok()
            .flatten()
            .map_or(0, |m| m.committed_jobs) as usize;
        if done >= before_last {
            break done;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before the last chunk was seen"
        );
        assert!(start.elapsed() < Duration::from_secs(120), "too slow");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(
        seen, before_last,
        "a commit at {seen} jobs; chunk ends were expected ({before_last} before the last)"
    );
    signal(&child, "INT");
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    eprintln!(
        "SIGINT once {seen} of {BIG_JOBS} jobs (all before the last chunk) were committed: exit {:?}",
        o.status.code()
    );
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(!stderr.contains("interrupted"), "{stderr}");
    assert_tables_eq(&read_tables(out), reference, "SIGINT in the last chunk");
}

#[test]
fn sigint_and_sigterm_commit_finished_jobs_exit_3_and_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = big_reference(tmp.path());
    interrupt_then_resume(&reference, &tmp.path().join("int"), "INT");
    interrupt_then_resume(&reference, &tmp.path().join("term"), "TERM");
    interrupt_during_last_chunk(&reference, &tmp.path().join("last"));
}

/// A small deterministic generator for the kill delays, seeded from the clock (the seed is
/// printed, and `ILC_E2E_KILL_SEED` replays it).
fn kill_seed() -> u64 {
    std::env::var("ILC_E2E_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        })
}

fn next_unit(state: &mut u64) -> f64 {
    // splitmix64
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

#[test]
fn sigkill_at_random_times_loses_nothing_and_doubles_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = big_reference(tmp.path());
    let out = tmp.path().join("crashed");
    let seed = kill_seed();
    eprintln!("kill delays from ILC_E2E_KILL_SEED={seed}");
    let mut rng = seed;
    let mut committed = 0usize;
    let mut with_leftovers = 0;
    // The first kill comes early (before or during the first commit); later ones at a random
    // time after the run's first commit, so they land anywhere in work, pushes and commits.
    for round in 0..4 {
        let before = generation(&out);
        let mut child = spawn(&big(), &out, &["--commit-every", "0.2", "--threads", "2"]);
        let delay = if round == 0 {
            Duration::from_secs_f64(0.3 * next_unit(&mut rng))
        } else {
            wait_for_commit(&mut child, &out, before);
            Duration::from_secs_f64(1.2 * next_unit(&mut rng))
        };
        std::thread::sleep(delay);
        if let Some(status) = child.try_wait().unwrap() {
            // It finished before the kill: nothing left to crash.
            assert!(status.success(), "run exited {status} before the kill");
            committed = read_tables(&out).jobs.len();
            eprintln!("round {round}: finished before the kill at {delay:?}");
            break;
        }
        let how = if round == 2 {
            // Ctrl-C twice: the second one exits at once (130), like a crash for the folder.
            // Two SIGINTs pending at once merge into one, so the second is sent only once the
            // first has been delivered.
            signal(&child, "INT");
            wait_until_delivered(&child, 2);
            signal(&child, "INT");
            let o = child.wait_with_output().unwrap();
            let stderr = String::from_utf8_lossy(&o.stderr);
            // Only if the run ended on its own between the two signals may it exit 0 or 3.
            let ended_first = stderr.contains("jobs committed in");
            assert!(
                o.status.code() == Some(130) || ended_first,
                "exit {:?} after a second SIGINT:\n{stderr}",
                o.status.code()
            );
            if o.status.code() == Some(130) {
                "SIGINT x2 (exit 130)"
            } else {
                "SIGINT x2 (the run ended before the second)"
            }
        } else {
            child.kill().unwrap(); // SIGKILL
            let status = child.wait().unwrap();
            assert_eq!(status.code(), None, "killed by a signal");
            "SIGKILL"
        };
        let left = leftovers(&out);
        with_leftovers += usize::from(!left.is_empty());
        if read_manifest(&out).unwrap().is_some() {
            let t = read_tables(&out);
            assert!(t.jobs.len() >= committed, "a crash lost committed jobs");
            committed = t.jobs.len();
            assert_tables_subset(&t, &reference, &format!("after kill {round}"));
        }
        eprintln!(
            "round {round}: {how} after {delay:?}: {committed} jobs committed, {} leftover files",
            left.len()
        );
    }
    eprintln!("{with_leftovers} rounds left uncommitted files behind");
    let err = run_ok(&big(), &out, &["--threads", "2"]);
    assert!(
        err.contains(&format!("{BIG_JOBS} jobs, {committed} already committed")),
        "{err}"
    );
    assert_tables_eq(&read_tables(&out), &reference, "resumed after SIGKILLs");
    assert_only_committed_files(&out);
}

#[test]
fn stray_part_files_are_removed_and_never_read() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole");
    run_ok(&small(), &whole, &[]);
    let reference = read_tables(&whole);

    // A folder with one shard committed, then garbage where parts live: a non-Parquet file
    // named like a part, a truncated copy of a real part, and junk in the staging folder.
    let out = tmp.path().join("res");
    run_ok(&small(), &out, &["--shard", "0/3"]);
    let before = read_tables(&out);
    let m = read_manifest(&out).unwrap().unwrap();
    let real = out.join("jobs").join(&m.parts(Table::Jobs)[0].file);
    let bytes = std::fs::read(&real).unwrap();
    let strays = [
        out.join("jobs/part-999999.parquet"),
        out.join("jobs/part-000000.parquet"),
        out.join("curves/notes.txt"),
        out.join("_staging/part-999998.parquet"),
    ];
    std::fs::write(&strays[0], b"this is not parquet").unwrap();
    std::fs::write(&strays[1], &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(&strays[2], b"junk").unwrap();
    std::fs::write(&strays[3], &bytes).unwrap();
    // A reader never looks at them.
    assert_tables_eq(&read_tables(&out), &before, "read with strays present");

    // The next run removes them, resumes, and completes.
    let err = run_ok(&small(), &out, &[]);
    let done = before.jobs.len();
    assert!(
        err.contains(&format!("{SMALL_JOBS} jobs, {done} already committed")),
        "{err}"
    );
    for s in &strays {
        assert!(!s.exists(), "{} survived the run", s.display());
    }
    assert_tables_eq(&read_tables(&out), &reference, "resumed over strays");
    assert_only_committed_files(&out);

    // --fresh on a results folder starts over: nothing resumed, same results, old parts gone.
    let old: Vec<String> = Table::ALL
        .iter()
        .flat_map(|t| {
            read_manifest(&out)
                .unwrap()
                .unwrap()
                .parts(*t)
                .iter()
                .map(|p| p.file.clone())
                .collect::<Vec<_>>()
        })
        .collect();
    let err = run_ok(&small(), &out, &["--fresh"]);
    assert!(
        err.contains(&format!(
            "{SMALL_JOBS} jobs, 0 already committed, {SMALL_JOBS} to run"
        )),
        "{err}"
    );
    assert_tables_eq(&read_tables(&out), &reference, "after --fresh");
    assert_only_committed_files(&out);
    let now: BTreeSet<String> = Table::ALL
        .iter()
        .flat_map(|t| {
            read_manifest(&out)
                .unwrap()
                .unwrap()
                .parts(*t)
                .iter()
                .map(|p| p.file.clone())
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(
        old.iter().all(|f| !now.contains(f)),
        "--fresh kept old parts {old:?}"
    );
}

#[test]
fn a_folder_that_is_not_a_results_folder_is_refused_and_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("mine");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("thesis.tex"), b"precious").unwrap();
    for extra in [&["--fresh"][..], &[][..]] {
        let r = run(&small(), &dir, extra);
        assert_eq!(r.code, 2, "{extra:?}:\n{}", r.stderr);
        assert!(
            r.stderr.contains(&dir.display().to_string()),
            "{}",
            r.stderr
        );
        assert!(r.stderr.contains("not"), "{}", r.stderr);
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["thesis.tex"], "{extra:?} touched the folder");
        assert_eq!(std::fs::read(dir.join("thesis.tex")).unwrap(), b"precious");
    }
}

#[test]
fn a_changed_study_does_not_resume_into_an_existing_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("res");
    run_ok(&small(), &out, &["--shard", "0/3"]);
    let before = read_tables(&out);
    let changed = tmp.path().join("changed.toml");
    let text = std::fs::read_to_string(small())
        .unwrap()
        .replace("max_trials = 12", "max_trials = 13");
    std::fs::write(&changed, text).unwrap();
    let r = run(&changed, &out, &[]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains(&out.display().to_string()),
        "{}",
        r.stderr
    );
    assert_tables_eq(&read_tables(&out), &before, "after the refused run");
}

/// A study whose text is unchanged but whose data file (a CSV reference, a Markov plant's
/// impulse response) was edited must not resume into the folder: the new data gives new job
/// keys, and the folder would hold the old and the new results side by side.
#[test]
fn an_edited_data_file_does_not_resume_into_an_existing_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("data.toml");
    std::fs::write(
        &study,
        r#"[study]
name = "data"
[sampling]
dt = 0.05
samples = 5
[[plants]]
name = "measured"
kind = "markov"
dt = 0.05
path = "h.csv"
[[references]]
name = "recorded"
kind = "csv"
path = "yd.csv"
[[laws]]
law = "p-type"
gains.lp1 = [0.5, 0.8]
[run]
max_trials = 4
"#,
    )
    .unwrap();
    let (h, yd) = (tmp.path().join("h.csv"), tmp.path().join("yd.csv"));
    std::fs::write(&h, "0.5\n0.25\n0.125\n0.0625\n0.03125\n").unwrap();
    std::fs::write(&yd, "t,y\n0,0\n0.05,0.1\n0.1,0.2\n0.15,0.3\n0.2,0.4\n").unwrap();
    let out = tmp.path().join("res");
    run_ok(&study, &out, &[]);
    let before = read_tables(&out);
    assert_eq!(before.jobs.len(), 2);
    // Unchanged text and data: resumes, nothing left to run.
    run_ok(&study, &out, &[]);
    assert_tables_eq(&read_tables(&out), &before, "after the resumed run");
    for (file, edited) in [
        (&h, "0.5\n0.25\n0.125\n0.0625\n0.04\n"),
        (&yd, "t,y\n0,0\n0.05,0.1\n0.1,0.2\n0.15,0.3\n0.2,0.5\n"),
    ] {
        let original = std::fs::read_to_string(file).unwrap();
        std::fs::write(file, edited).unwrap();
        let r = run(&study, &out, &[]);
        assert_eq!(r.code, 2, "{}", r.stderr);
        assert!(
            r.stderr.contains("different study") && r.stderr.contains("data files"),
            "{}",
            r.stderr
        );
        assert_tables_eq(&read_tables(&out), &before, "after the refused run");
        std::fs::write(file, original).unwrap();
    }
    // With the original data back it resumes again; --fresh after an edit starts over.
    run_ok(&study, &out, &[]);
    std::fs::write(&h, "0.5\n0.25\n0.125\n0.0625\n0.04\n").unwrap();
    run_ok(&study, &out, &["--fresh"]);
    let after = read_tables(&out);
    assert_eq!(after.jobs.len(), 2);
    assert!(after.jobs.keys().all(|k| !before.jobs.contains_key(k)));
}

#[test]
fn bad_flags_and_studies_exit_2_with_a_message_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let bad_study = tmp.path().join("typo.toml");
    std::fs::write(
        &bad_study,
        std::fs::read_to_string(small())
            .unwrap()
            .replace("tolerance = 1e-3", "tolerence = 1e-3"),
    )
    .unwrap();
    let missing = tmp.path().join("no-such-study.toml");
    let small = small();
    let cases: Vec<(&Path, Vec<&str>, Vec<String>)> = vec![
        (
            &small,
            vec!["--threads", "0"],
            vec!["--threads".into(), "at least 1".into()],
        ),
        (
            &small,
            vec!["--shard", "3/2"],
            vec!["3/2".into(), "less than the count".into()],
        ),
        (
            &small,
            vec!["--shard", "1/0"],
            vec!["1/0".into(), "count".into()],
        ),
        (
            &small,
            vec!["--shard", "half"],
            vec!["half".into(), "i/n".into()],
        ),
        (
            &small,
            vec!["--shard", "auto"],
            vec!["SLURM_ARRAY_TASK_ID".into()],
        ),
        (
            &small,
            vec!["--commit-every", "0"],
            vec!["--commit-every".into()],
        ),
        (
            &small,
            vec!["--commit-every", "NaN"],
            vec!["--commit-every".into()],
        ),
        (
            &small,
            vec!["--batch-jobs", "0"],
            vec!["--batch-jobs".into()],
        ),
        (
            &small,
            vec!["--progress", "fancy"],
            vec!["fancy".into(), "--progress".into()],
        ),
        (
            &missing,
            vec![],
            vec!["no-such-study.toml".into(), "cannot read".into()],
        ),
        (
            &bad_study,
            vec![],
            vec![
                "typo.toml:".into(),
                "tolerence".into(),
                "did you mean `tolerance`".into(),
            ],
        ),
    ];
    for (i, (study, args, needles)) in cases.iter().enumerate() {
        let out = tmp.path().join(format!("out{i}"));
        let r = run(study, &out, args);
        assert_eq!(r.code, 2, "{args:?} on {}:\n{}", study.display(), r.stderr);
        for n in needles {
            assert!(
                r.stderr.contains(n.as_str()),
                "{args:?}: no `{n}` in:\n{}",
                r.stderr
            );
        }
        assert!(!out.exists(), "{args:?}: the output folder was created");
    }
}

#[test]
fn commit_intervals_too_long_for_a_duration_are_usage_errors_not_panics() {
    let tmp = tempfile::tempdir().unwrap();
    for every in ["1e300", "1e20"] {
        let out = tmp.path().join(format!("out-{every}"));
        let r = run(&small(), &out, &["--commit-every", every]);
        assert_eq!(r.code, 2, "--commit-every {every}:\n{}", r.stderr);
        assert!(r.stderr.contains("--commit-every"), "{}", r.stderr);
        assert!(
            !out.exists(),
            "--commit-every {every} created the results folder"
        );
    }
}

#[test]
fn an_output_path_that_is_a_file_is_bad_input_and_the_file_is_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("notes.txt");
    std::fs::write(&file, "keep me").unwrap();
    for out in [file.clone(), file.join("results")] {
        let r = run(&small(), &out, &[]);
        assert_eq!(r.code, 2, "--out {}:\n{}", out.display(), r.stderr);
        assert!(r.stderr.contains("is not a folder"), "{}", r.stderr);
        let r = run(&small(), &out, &["--fresh"]);
        assert_eq!(r.code, 2, "--fresh --out {}:\n{}", out.display(), r.stderr);
    }
    let summary = cli().arg("summary").arg(&file).output().unwrap();
    assert_eq!(summary.status.code(), Some(2), "{summary:?}");
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep me");
}

#[test]
fn a_folder_of_another_results_schema_version_is_bad_input_and_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("results");
    run_ok(&small(), &out, &[]);
    let manifest = out.join("_manifest").join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let edited = text.replacen("\"schema_version\": 1,", "\"schema_version\": 99,", 1);
    assert_ne!(edited, text, "no schema_version in:\n{text}");
    std::fs::write(&manifest, &edited).unwrap();
    // A folder written by another version is the wrong folder for this build (README: exit 2),
    // not an I/O failure of the output (74).
    let r = run(&small(), &out, &[]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(r.stderr.contains("schema version 99"), "{}", r.stderr);
    let summary = cli().arg("summary").arg(&out).output().unwrap();
    assert_eq!(summary.status.code(), Some(2), "{summary:?}");
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), edited);
}

#[test]
fn a_manifest_part_name_leading_outside_the_folder_is_a_damaged_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("results");
    run_ok(&small(), &out, &[]);
    let manifest = out.join("_manifest").join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let edited = text.replacen("\"part-000001.parquet\"", "\"../../x.parquet\"", 1);
    assert_ne!(edited, text, "no part-000001.parquet in:\n{text}");
    std::fs::write(&manifest, &edited).unwrap();
    // The named file exists (a copy of a real part), so only the name check can refuse it.
    let part = std::fs::read_dir(out.join("jobs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "parquet"))
        .unwrap();
    std::fs::copy(&part, tmp.path().join("x.parquet")).unwrap();
    let o = cli().arg("summary").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(74), "{stderr}");
    assert!(
        stderr.contains(&manifest.display().to_string()) && stderr.contains("../../x.parquet"),
        "{stderr}"
    );
    let r = run(&small(), &out, &[]);
    assert_eq!(r.code, 74, "{}", r.stderr);
    assert!(r.stderr.contains("../../x.parquet"), "{}", r.stderr);
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), edited);
    assert!(tmp.path().join("x.parquet").exists());
}

#[test]
fn summary_of_a_folder_with_a_missing_or_truncated_curves_or_signals_part_exits_74() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("results");
    run_ok(&small(), &out, &[]);
    let ok = cli().arg("summary").arg(&out).output().unwrap();
    assert_eq!(ok.status.code(), Some(0), "{ok:?}");
    let first_part = |table: &str| {
        let mut parts: Vec<PathBuf> = std::fs::read_dir(out.join(table))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        parts.sort();
        parts.remove(0)
    };
    let curves = first_part("curves");
    let kept = std::fs::read(&curves).unwrap();
    std::fs::remove_file(&curves).unwrap();
    let o = cli().arg("summary").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(74), "{stderr}");
    assert!(
        stderr.contains(&curves.display().to_string()) && stderr.contains("missing"),
        "{stderr}"
    );
    std::fs::write(&curves, &kept).unwrap();
    let signals = first_part("signals");
    let bytes = std::fs::read(&signals).unwrap();
    std::fs::write(&signals, &bytes[..bytes.len() - 100]).unwrap();
    let o = cli().arg("summary").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(74), "{stderr}");
    assert!(
        stderr.contains(&signals.display().to_string()) && stderr.contains("bytes long"),
        "{stderr}"
    );
}

/// A random gain draw too large for `check` to enumerate (1,100,000 values) between two adjacent
/// floats repeats a value at once: the run commits what finished before the repeat and exits 2
/// naming the study and the job, and a rerun (which skips the committed key's repeats) says so
/// too instead of reporting a complete run.
#[test]
fn a_study_that_repeats_a_job_is_refused_while_running_with_exit_2() {
    let tmp = tempfile::tempdir().unwrap();
    let study = tmp.path().join("repeats.toml");
    std::fs::write(
        &study,
        r#"
[study]
name = "repeats"
seed = 1

[sampling]
dt = 0.05
samples = 21

[[plants]]
name = "first-order"
kind = "continuous"
A = [[-2]]
B = [[1]]
C = [[2]]
D = [[1]]

[[references]]
name = "sine"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "p-type"
gains.lp1 = { uniform = [0.5, 0.5000000000000001], n = 1100000, seed = 3 }

[run]
max_trials = 3
"#,
    )
    .unwrap();
    let check = cli().arg("check").arg(&study).output().unwrap();
    assert_eq!(check.status.code(), Some(0), "{check:?}");
    let out = tmp.path().join("results");
    let r = run(&study, &out, &[]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains(&study.display().to_string())
            && r.stderr.contains("repeats an earlier job")
            && r.stderr.contains("Use fewer draws"),
        "{}",
        r.stderr
    );
    let committed = ResultsReader::open(&out).unwrap().manifest().committed_jobs;
    assert!(committed >= 1, "the jobs before the repeat are committed");
    let again = run(&study, &out, &[]);
    assert_eq!(again.code, 2, "{}", again.stderr);
    assert!(
        again.stderr.contains("repeat") && again.stderr.contains(&study.display().to_string()),
        "{}",
        again.stderr
    );
}
