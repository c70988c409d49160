//! The generated sbatch scripts: snapshots of their text, `bash -n`, and running them under bash with
//! the environment Slurm gives an array task (a stand-in binary records what it was asked to do).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ilc_slurm::{render, MaxArraySizeSource, SbatchOptions, SlurmError, TimeLimit};

fn opts(shards: u32) -> SbatchOptions {
    SbatchOptions::new(
        "/shared/studies/gain-sweep.toml",
        "/shared/results/gain-sweep",
        "/shared/bin/ilc-sweep",
        shards,
    )
}

#[test]
fn single_array_defaults() {
    let plan = render(&opts(8)).unwrap();
    assert_eq!(plan.scripts.len(), 1);
    assert_eq!(
        plan.log_dir,
        Path::new("/shared/results/gain-sweep/_slurm/logs")
    );
    assert_eq!(
        plan.scripts[0].path,
        Path::new("/shared/results/gain-sweep/_slurm/ilc-gain-sweep.sbatch")
    );
    insta::assert_snapshot!("single_array_defaults", plan.scripts[0].text);
    insta::assert_snapshot!("single_array_defaults_submit", plan.submit_text);
}

#[test]
fn split_arrays_with_every_option() {
    let mut o = opts(2500);
    o.throttle = Some(50);
    o.cpus_per_task = 8;
    o.time = Some(TimeLimit::parse("1-12:00").unwrap());
    o.partition = Some("compute".into());
    o.job_name = Some("gains".into());
    o.max_array_size = Some((1001, MaxArraySizeSource::Cluster));
    o.extra = vec!["--account=ilc-lab".into(), "--mem-per-cpu=2G".into()];
    let plan = render(&o).unwrap();
    let names: Vec<_> = plan
        .scripts
        .iter()
        .map(|s| s.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["gains.0.sbatch", "gains.1.sbatch", "gains.2.sbatch"]
    );
    let offsets: Vec<_> = plan
        .scripts
        .iter()
        .map(|s| (s.chunk.offset, s.chunk.len))
        .collect();
    assert_eq!(offsets, [(0, 1001), (1001, 1001), (2002, 498)]);
    insta::assert_snapshot!("split_first", plan.scripts[0].text);
    insta::assert_snapshot!("split_last", plan.scripts[2].text);
    insta::assert_snapshot!("split_submit", plan.submit_text);
}

#[test]
fn paths_needing_quotes_are_quoted_in_the_command() {
    let mut o = SbatchOptions::new(
        "/home/me/my studies/it's.toml",
        "/scratch/out",
        "/opt/ilc sweep/ilc-sweep",
        2,
    );
    o.max_array_size = Some((10, MaxArraySizeSource::User));
    let plan = render(&o).unwrap();
    let text = &plan.scripts[0].text;
    assert!(
        text.contains(
            "exec '/opt/ilc sweep/ilc-sweep' run '/home/me/my studies/it'\\''s.toml' --shard"
        ),
        "{text}"
    );
    assert!(text.contains("#SBATCH --job-name=ilc-it_s\n"), "{text}");
    bash_n(text);
}

#[test]
fn bad_options_are_errors_naming_the_option() {
    let cases: Vec<(SbatchOptions, &str)> = vec![
        (opts(0), "--shards"),
        (
            SbatchOptions {
                throttle: Some(0),
                ..opts(4)
            },
            "--throttle",
        ),
        (
            SbatchOptions {
                cpus_per_task: 0,
                ..opts(4)
            },
            "--cpus-per-task",
        ),
        (
            SbatchOptions {
                time: Some(TimeLimit::parse("2").unwrap()),
                ..opts(4)
            },
            "--time 00:02:00",
        ),
        (
            SbatchOptions {
                max_array_size: Some((0, MaxArraySizeSource::Cluster)),
                ..opts(4)
            },
            "MaxArraySize is 0",
        ),
        (
            SbatchOptions::new("rel/study.toml", "/o", "/b", 4),
            "STUDY 'rel/study.toml': must be an absolute path",
        ),
        (SbatchOptions::new("/s.toml", "out", "/b", 4), "--out 'out'"),
        (
            SbatchOptions::new("/s.toml", "/o", "ilc-sweep", 4),
            "binary 'ilc-sweep'",
        ),
        (
            SbatchOptions::new("/s.toml", "/my results", "/b", 4),
            "cannot contain ' '",
        ),
        (
            SbatchOptions::new("/s.toml", "/res%ults", "/b", 4),
            "cannot contain '%'",
        ),
        (
            SbatchOptions {
                partition: Some("a b".into()),
                ..opts(4)
            },
            "--partition 'a b'",
        ),
        (
            SbatchOptions {
                extra: vec!["account=x".into()],
                ..opts(4)
            },
            "--sbatch-option 'account=x'",
        ),
        (
            SbatchOptions {
                extra: vec!["--comment=a b".into()],
                ..opts(4)
            },
            "without spaces",
        ),
        (
            SbatchOptions {
                signal_lead_secs: 0,
                ..opts(4)
            },
            "signal lead 0",
        ),
    ];
    for (o, want) in cases {
        let e = render(&o).unwrap_err().to_string();
        assert!(e.contains(want), "want {want:?} in: {e}");
    }
}

#[test]
fn write_creates_folders_and_executable_scripts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let mut o = SbatchOptions::new("/s/study.toml", &out, "/b/ilc-sweep", 5);
    o.max_array_size = Some((2, MaxArraySizeSource::User));
    let plan = render(&o).unwrap();
    let written = plan.write().unwrap();
    assert_eq!(written.len(), 4, "3 arrays + submit.sh");
    assert!(plan.script_dir.join("options.json").is_file());
    assert!(plan.log_dir.is_dir());
    for p in &written {
        let text = std::fs::read_to_string(p).unwrap();
        bash_n(&text);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(
                std::fs::metadata(p).unwrap().permissions().mode() & 0o777,
                0o755
            );
        }
    }
    // No temporary files are left beside the scripts.
    let names: Vec<_> = std::fs::read_dir(&plan.script_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        names.len(),
        6,
        "3 arrays, submit.sh, options.json, logs/: {names:?}"
    );
}

#[test]
fn write_reports_the_path_that_failed() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, "not a folder").unwrap();
    let plan = render(&SbatchOptions::new("/s.toml", &blocker, "/b", 1)).unwrap();
    let e = plan.write().unwrap_err();
    assert!(matches!(e, SlurmError::Io { .. }));
    assert!(e.to_string().contains("file/_slurm"), "{e}");
}

fn bash_n(text: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.sh");
    std::fs::write(&p, text).unwrap();
    let out = Command::new("bash").arg("-n").arg(&p).output().unwrap();
    assert!(
        out.status.success(),
        "bash -n: {}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn generated_scripts_pass_bash_n() {
    for shards in [1, 7, 2500] {
        let mut o = opts(shards);
        o.throttle = Some(3);
        o.time = Some(TimeLimit::parse("30").unwrap());
        let plan = render(&o).unwrap();
        for s in &plan.scripts {
            bash_n(&s.text);
        }
        bash_n(&plan.submit_text);
    }
}

/// A stand-in for ilc-sweep: records its arguments, then waits for USR1 and records that it got it.
fn fake_binary(dir: &Path) -> PathBuf {
    let bin = dir.join("fake-ilc-sweep");
    std::fs::write(
        &bin,
        "#!/bin/bash\n\
         printf '%s\\n' \"$@\" > \"$FAKE_OUT/args\"\n\
         trap 'echo USR1 > \"$FAKE_OUT/signal\"; exit 0' USR1\n\
         echo ready > \"$FAKE_OUT/ready\"\n\
         for i in $(seq 1 300); do sleep 0.1; done\n\
         exit 7\n",
    )
    .unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    bin
}

fn wait_for(path: &Path) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs the script as Slurm would (bash, array environment) and signals the batch shell's PID with
/// USR1, as `--signal=B:USR1@...` does: the stand-in must see the right shard and get the signal.
#[test]
fn batch_shell_runs_the_right_shard_and_passes_usr1_on() {
    let dir = tempfile::tempdir().unwrap();
    let bin = fake_binary(dir.path());
    let mut o = SbatchOptions::new("/s/study.toml", dir.path().join("out"), &bin, 25);
    o.max_array_size = Some((10, MaxArraySizeSource::User));
    let plan = render(&o).unwrap();
    let script = &plan.scripts[1]; // shards 10..20
    let path = dir.path().join("task.sbatch");
    std::fs::write(&path, &script.text).unwrap();
    let child = Command::new("bash")
        .arg(&path)
        .env("SLURM_ARRAY_TASK_ID", "3")
        .env("SLURM_CPUS_PER_TASK", "6")
        .env("SLURM_JOB_ID", "42")
        .env("SLURM_ARRAY_JOB_ID", "40")
        .env("FAKE_OUT", dir.path())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&dir.path().join("ready"));
    let status = Command::new("kill")
        .arg("-USR1")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "the stand-in exits 0 only from its USR1 trap"
    );
    assert_eq!(
        std::fs::read_to_string(dir.path().join("signal")).unwrap(),
        "USR1\n"
    );
    let args = std::fs::read_to_string(dir.path().join("args")).unwrap();
    let want = format!(
        "run\n/s/study.toml\n--shard\n13/25\n--out\n{}\n--threads\n6\n",
        dir.path().join("out").display()
    );
    assert_eq!(args, want);
    let log = String::from_utf8_lossy(&out.stdout);
    assert!(
        log.contains("ilc-sweep: shard 13/25 as 40_3 (job 42, restart 0)"),
        "{log}"
    );
}

#[test]
fn batch_shell_refuses_outside_slurm_and_out_of_range_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let bin = fake_binary(dir.path());
    let plan = render(&SbatchOptions::new("/s/study.toml", "/o", &bin, 4)).unwrap();
    let path = dir.path().join("task.sbatch");
    std::fs::write(&path, &plan.scripts[0].text).unwrap();
    let run = |task: Option<&str>| {
        let mut c = Command::new("bash");
        c.arg(&path)
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env("FAKE_OUT", dir.path());
        if let Some(t) = task {
            c.env("SLURM_ARRAY_TASK_ID", t);
        }
        c.output().unwrap()
    };
    let none = run(None);
    assert_eq!(none.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&none.stderr).contains("submit it with sbatch"));
    let high = run(Some("4"));
    assert_eq!(high.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&high.stderr)
        .contains("is shard 4, outside this array's shards 0-3"));
    assert!(
        !dir.path().join("args").exists(),
        "the binary must not have run"
    );
}

#[test]
fn options_record_round_trips_and_rebuilds_the_plan() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let mut o = SbatchOptions::new("/s/study.toml", &out, "/b/ilc-sweep", 9);
    o.throttle = Some(2);
    o.time = Some(TimeLimit::parse("2-00").unwrap());
    o.partition = Some("short".into());
    o.max_array_size = Some((4, MaxArraySizeSource::Cluster));
    o.extra = vec!["--qos=low".into()];
    let plan = render(&o).unwrap();
    plan.write().unwrap();
    let back = SbatchOptions::load(&out).unwrap().expect("record written");
    assert_eq!(back, o);
    // `collect` can rebuild the plan and print the commands that rerun shards 1 and 8.
    let cmds = render(&back).unwrap().resubmit_commands(&[1, 8]).unwrap();
    let s = out.join("_slurm");
    assert_eq!(
        cmds,
        [
            format!(
                "sbatch --array=1%2 {}",
                s.join("ilc-study.0.sbatch").display()
            ),
            format!(
                "sbatch --array=0%2 {}",
                s.join("ilc-study.2.sbatch").display()
            ),
        ]
    );
    assert_eq!(
        SbatchOptions::load(dir.path()).unwrap(),
        None,
        "no record there"
    );
}

#[test]
fn damaged_records_are_errors_naming_the_file() {
    let p = Path::new("/r/_slurm/options.json");
    for (text, why) in [
        ("{", "EOF"),
        (r#"{"format": 2, "options": {}}"#, "missing field"),
        ("[]", "invalid length 0"),
    ] {
        let e = SbatchOptions::from_record(text, p).unwrap_err().to_string();
        assert!(
            e.starts_with("/r/_slurm/options.json: not an ilc-slurm options record"),
            "{e}"
        );
        assert!(e.contains(why), "{why}: {e}");
    }
    let good = SbatchOptions::new("/s.toml", "/o", "/b", 3).to_record();
    let future = good.replace("\"format\": 1", "\"format\": 2");
    let e = SbatchOptions::from_record(&future, p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("format 2 is not 1"), "{e}");
    let unknown = good.replace("\"shards\": 3", "\"shards\": 3, \"colour\": \"red\"");
    let e = SbatchOptions::from_record(&unknown, p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown field `colour`"), "{e}");
    let bad_time = good.replace("\"time\": null", "\"time\": \"soon\"");
    let e = SbatchOptions::from_record(&bad_time, p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--time 'soon'"), "{e}");
}
