//! End-to-end tests of `ilc-sweep check` and `ilc-sweep plan`: output and exit codes.

use std::path::PathBuf;

use assert_cmd::Command;
use predicates::prelude::*;

fn minimal() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../studies/examples/minimal.toml")
}

fn cli() -> Command {
    let mut c = Command::cargo_bin("ilc-sweep").unwrap();
    for v in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
    ] {
        c.env_remove(v);
    }
    c
}

/// `ilc-sweep slurm minimal.toml ARGS --max-array-size 1001 --out OUT`.
fn slurm(args: &[&str], out: &std::path::Path) -> Command {
    let mut c = cli();
    c.arg("slurm")
        .arg(minimal())
        .args(args)
        .args(["--max-array-size", "1001", "--out"])
        .arg(out);
    c
}

#[test]
fn check_accepts_a_valid_study() {
    cli()
        .arg("check")
        .arg(minimal())
        .assert()
        .code(0)
        .stdout(predicate::str::contains("minimal.toml: ok (6 jobs)"));
}

#[test]
fn check_rejects_a_bad_study_with_positions_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(minimal())
        .unwrap()
        .replace("horizon = 2.0", "horizon = 2.005");
    std::fs::write(&bad, text).unwrap();
    cli()
        .arg("check")
        .arg(minimal())
        .arg(&bad)
        .assert()
        .code(2)
        .stdout(predicate::str::contains("ok (6 jobs)"))
        .stderr(predicate::str::contains(
            "bad.toml:12:11: sampling.horizon: horizon 2.005 s is not a whole number of steps",
        ));
}

#[test]
fn check_of_a_missing_file_is_exit_2() {
    cli()
        .args(["check", "no/such/study.toml"])
        .assert()
        .code(2)
        .stderr(predicate::str::contains(
            "no/such/study.toml: cannot read the study file",
        ));
}

#[test]
fn usage_errors_are_exit_2_and_help_is_exit_0() {
    cli().assert().code(2);
    cli().args(["check"]).assert().code(2);
    cli().args(["frobnicate"]).assert().code(2);
    cli()
        .args(["--help"])
        .assert()
        .code(0)
        .stdout(predicate::str::contains("Exit codes"));
}

#[test]
fn plan_json_has_jobs_trials_and_operators() {
    let out = cli()
        .arg("plan")
        .arg(minimal())
        .arg("--json")
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["jobs"], 6);
    assert_eq!(v["max_trials"], 6 * 20);
    assert_eq!(v["max_trials_per_job"], 20);
    assert_eq!(v["operators"], 2); // K2 = 0.1 for the fast law, 0 for p-type
    assert!(v["memory_estimate_bytes"].as_u64().unwrap() > 0);
    assert!(v["runtime_estimate_seconds"].as_f64().unwrap() > 0.0);
    // The engine's estimate of 6 short jobs: the fixed start-up and a little more.
    let engine = v["engine_estimate_seconds"].as_f64().unwrap();
    assert!((0.015..0.1).contains(&engine), "{engine}");
    let kernels = v["kernel_jobs"].as_object().unwrap();
    let counted: f64 = kernels.values().map(|n| n.as_f64().unwrap()).sum();
    assert_eq!(counted, 6.0, "{kernels:?}");
    // Both jobs' operators run on the state-space kernel (N = 201, E3 has n = 2): each holds
    // its Markov parameters and free response, 201 x 3 values, not the dense 3 x 201^2.
    assert_eq!(kernels.keys().collect::<Vec<_>>(), ["state-space"]);
    assert_eq!(v["engine_largest_operator_bytes"], 8 * 201 * 3);
    assert_eq!(v["engine_all_operators_bytes"], 2 * 8 * 201 * 3);
    assert_eq!(v["largest_operator_bytes"], 8 * 201 * 201 * 3);
    let (engine, dense) = (
        v["engine_memory_estimate_bytes"].as_u64().unwrap(),
        v["memory_estimate_bytes"].as_u64().unwrap(),
    );
    assert!(engine > 0 && engine < dense, "{engine} vs {dense}");
}

#[test]
fn plan_text_names_the_estimate_basis() {
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--threads", "3", "--gflops", "2"])
        .assert()
        .code(0)
        .stdout(predicate::str::contains("jobs            6"))
        .stdout(predicate::str::contains("at 2 GFLOP/s x 3 thread(s)"))
        .stdout(predicate::str::contains(
            "(the engine's cost model on 3 thread(s): ",
        ));
}

#[test]
fn plan_shards_add_up() {
    let mut total = 0;
    for i in 0..3 {
        let out = cli()
            .arg("plan")
            .arg(minimal())
            .args(["--json", "--shard", &format!("{i}/3")])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(0));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["shard"], format!("{i}/3"));
        total += v["jobs"].as_u64().unwrap();
    }
    assert_eq!(total, 6);
}

#[test]
fn bad_shards_are_exit_2() {
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--shard", "5/4"])
        .assert()
        .code(2)
        .stderr(predicate::str::contains(
            "shard index 5 must be less than the count 4",
        ));
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--shard", "0/0"])
        .assert()
        .code(2)
        .stderr(predicate::str::contains(
            "the shard count must be at least 1",
        ));
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--shard", "auto"])
        .assert()
        .code(2)
        .stderr(predicate::str::contains(
            "--shard auto needs a Slurm job array",
        ));
}

#[test]
fn shard_auto_reads_the_slurm_array() {
    let out = cli()
        .arg("plan")
        .arg(minimal())
        .args(["--json", "--shard", "auto"])
        .env("SLURM_ARRAY_TASK_ID", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "2")
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["shard"], "1/2");
}

#[test]
fn bad_estimate_flags_are_exit_2() {
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--gflops", "0"])
        .assert()
        .code(2);
    cli()
        .arg("plan")
        .arg(minimal())
        .args(["--threads", "0"])
        .assert()
        .code(2);
}

/// A study whose plant cases times gain points exceed 2^64 (each factor alone fits).
fn overflowing_study(dir: &std::path::Path) -> PathBuf {
    let text = std::fs::read_to_string(minimal()).unwrap();
    let text = format!(
        "{text}\n[[plants]]\nname = \"family\"\nkind = \"second-order\"\nkappa = {{ linspace = [1, 2, 1000000000000] }}\nw0 = 3\ndelta = 0.5\n\n[[laws]]\nlaw = \"pd-type\"\ngains = {{ lp = {{ linspace = [2, 3, 1000000000000] }}, ld = 0 }}\n"
    );
    let path = dir.join("overflow.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_job_count_beyond_2_64_is_bad_input_for_every_command_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let study = overflowing_study(dir.path());
    let out = dir.path().join("results");
    for args in [
        vec!["check"],
        vec!["plan"],
        vec!["run", "--progress", "none", "--out"],
        vec!["slurm", "--shards", "2", "--max-array-size", "10", "--out"],
    ] {
        let mut c = cli();
        c.arg(args[0]).arg(&study).args(&args[1..]);
        if args.last() == Some(&"--out") {
            c.arg(&out);
        }
        c.assert()
            .code(2)
            .stderr(predicate::str::contains("more than 2^64 jobs"));
    }
    assert!(!out.exists(), "a refused study created {}", out.display());
}

#[test]
fn thread_counts_beyond_the_limit_are_usage_errors() {
    for cmd in ["plan", "run"] {
        cli()
            .arg(cmd)
            .arg(minimal())
            .args(["--threads", "1000000"])
            .assert()
            .code(2)
            .stderr(predicate::str::contains(
                "--threads 1000000 is more than the 1024",
            ));
    }
}

#[test]
fn slurm_refuses_shard_counts_that_would_write_millions_of_scripts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    // 4294967295 shards of at most 1001 tasks: 4.3 million sbatch scripts (gigabytes) were written.
    slurm(&["--shards", "4294967295"], &out)
        .assert()
        .code(2)
        .stderr(predicate::str::contains("job arrays"));
    // More shards than the study's 6 jobs.
    slurm(&["--shards", "7"], &out)
        .assert()
        .code(2)
        .stderr(predicate::str::contains("more than the study's 6 jobs"));
    assert!(!out.join("_slurm").exists());
    // An output path that is a file.
    let file = dir.path().join("notes.txt");
    std::fs::write(&file, "keep me").unwrap();
    slurm(&["--shards", "2"], &file)
        .assert()
        .code(2)
        .stderr(predicate::str::contains("is not a folder"));
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep me");
}

#[test]
fn a_refused_slurm_invocation_creates_no_folder() {
    let dir = tempfile::tempdir().unwrap();
    // Each is refused after the study is read: more shards than jobs, a time limit within the
    // signal lead, a results path sbatch cannot take, a time that is no time.
    for (out, extra, says) in [
        (
            "a/results",
            &["--shards", "7"][..],
            "more than the study's 6 jobs",
        ),
        (
            "b/results",
            &["--shards", "2", "--time", "1"][..],
            "must be longer than 120 s",
        ),
        ("c d/results", &["--shards", "2"][..], "cannot contain ' '"),
        (
            "e/results",
            &["--shards", "2", "--time", "soon"][..],
            "not a Slurm time limit",
        ),
    ] {
        let out = dir.path().join(out);
        slurm(extra, &out)
            .assert()
            .code(2)
            .stderr(predicate::str::contains(says));
        let top = dir
            .path()
            .join(out.strip_prefix(dir.path()).unwrap().iter().next().unwrap());
        assert!(
            !top.exists(),
            "refused `slurm {extra:?}` created {}",
            top.display()
        );
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    // An accepted one creates the folder, with `..` resolved the way the created folder resolves.
    let out = dir.path().join("f/../g/results");
    slurm(&["--shards", "2"], &out).assert().code(0);
    let made = dir.path().canonicalize().unwrap().join("g/results");
    assert!(made.join("_slurm/submit.sh").is_file());
    assert!(!dir.path().join("f").exists());
}

#[test]
fn slurm_refuses_empty_or_blank_partition_and_time_while_parsing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    for (flag, value, expected) in [
        ("--partition", "", "expected a partition name"),
        ("--partition", "  ", "expected a partition name"),
        ("--partition", "\t", "expected a partition name"),
        ("--time", "", "not a Slurm time limit (empty); use minutes"),
        (
            "--time",
            "   ",
            "not a Slurm time limit (empty); use minutes",
        ),
    ] {
        slurm(&["--shards", "2", flag, value], &out)
            .assert()
            .code(2)
            // clap's own message: the option, the value, then what is expected
            .stderr(predicate::str::contains(format!(
                "invalid value '{value}' for '{flag}"
            )))
            .stderr(predicate::str::contains(expected));
        assert!(
            !out.exists(),
            "`slurm {flag} {value:?}` created {}",
            out.display()
        );
    }
    // A real partition name is written as given.
    slurm(&["--shards", "2", "--partition", "compute"], &out)
        .assert()
        .code(0);
    let script = std::fs::read_dir(out.join("_slurm"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "sbatch"))
        .unwrap();
    assert!(std::fs::read_to_string(script)
        .unwrap()
        .contains("#SBATCH --partition=compute\n"));
}
