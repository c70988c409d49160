//! `ilc-sweep collect` (and `status`) on results folders built by running the binary shard by shard
//! (`run --shard I/N` into a folder set up by `ilc-sweep slurm`), then damaged the ways a Slurm run can
//! leave them: shards that never ran, a part file copied under another name, a job committed by two
//! overlapping runs of different shard counts, and the leftovers of a SIGKILLed task (stale lock of a dead
//! PID, a staged part never committed, a half-written part, a temporary manifest).
//!
//! What the design says (collect.rs, ilc-store's folder.rs/reader.rs): only the part files some writer's
//! manifest lists are committed and counted; a folder is complete when every planned job key is committed
//! exactly once; an incomplete folder exits 5, gets no `_SUCCESS` and is not touched (a task may still be
//! writing); a complete one is first cleaned of every file no manifest lists, then marked `_SUCCESS`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use assert_cmd::Command;
use ilc_store::{read_manifest, ResultsReader, Table};

const BIN: &str = env!("CARGO_BIN_EXE_ilc-sweep");

/// What a finished `ilc-sweep` said.
struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

impl Out {
    fn lines(&self) -> Vec<&str> {
        self.stdout.lines().collect()
    }

    fn has_line(&self, want: &str) -> bool {
        self.stdout.lines().any(|l| l == want)
    }

    fn sbatch_lines(&self) -> Vec<&str> {
        self.stdout
            .lines()
            .filter(|l| l.starts_with("sbatch "))
            .collect()
    }
}

fn ilc(args: &[&std::ffi::OsStr]) -> Out {
    let mut c = Command::new(BIN);
    for v in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
        "SLURM_CONF",
    ] {
        c.env_remove(v);
    }
    let o = c.args(args).output().expect("ilc-sweep runs");
    Out {
        code: o.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// A folder set up by `ilc-sweep slurm` for a copy of fixture `name` (so the study path is the test's).
struct Setup {
    _tmp: tempfile::TempDir,
    study: PathBuf,
    dir: PathBuf,
    shards: u32,
}

fn setup(name: &str, shards: u32) -> Setup {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().canonicalize().unwrap();
    let study = root.join("study.toml");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name),
        &study,
    )
    .unwrap();
    let dir = root.join("results");
    let o = ilc(&[
        "slurm".as_ref(),
        study.as_os_str(),
        "--shards".as_ref(),
        shards.to_string().as_ref(),
        "--out".as_ref(),
        dir.as_os_str(),
        "--max-array-size".as_ref(),
        "1001".as_ref(),
    ]);
    assert_eq!(o.code, 0, "slurm failed: {}{}", o.stdout, o.stderr);
    Setup {
        _tmp: tmp,
        study,
        dir,
        shards,
    }
}

impl Setup {
    fn run_shard(&self, i: u32, n: u32) -> Out {
        self.run_shard_into(&self.dir, i, n)
    }

    fn run_shard_into(&self, dir: &Path, i: u32, n: u32) -> Out {
        let o = ilc(&[
            "run".as_ref(),
            self.study.as_os_str(),
            "--shard".as_ref(),
            format!("{i}/{n}").as_ref(),
            "--out".as_ref(),
            dir.as_os_str(),
            "--threads".as_ref(),
            "2".as_ref(),
            "--progress".as_ref(),
            "none".as_ref(),
        ]);
        assert_eq!(o.code, 0, "run --shard {i}/{n} failed: {}", o.stderr);
        o
    }

    fn collect(&self) -> Out {
        ilc(&["collect".as_ref(), self.dir.as_os_str()])
    }

    fn status(&self) -> Out {
        ilc(&["status".as_ref(), self.dir.as_os_str()])
    }

    /// The one sbatch script `ilc-sweep slurm` wrote.
    fn script(&self) -> PathBuf {
        let scripts: Vec<PathBuf> = std::fs::read_dir(self.dir.join("_slurm"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "sbatch"))
            .collect();
        assert_eq!(scripts.len(), 1, "{scripts:?}");
        scripts[0].clone()
    }

    /// Planned job keys of each shard of the current plan (key mod shards).
    fn planned(&self) -> Vec<BTreeSet<u128>> {
        let s = ilc_study::Study::from_file(&self.study).unwrap();
        let mut by = vec![BTreeSet::new(); self.shards as usize];
        for j in s.jobs() {
            by[(j.key.0 % u128::from(self.shards)) as usize].insert(j.key.0);
        }
        by
    }

    fn success(&self) -> PathBuf {
        self.dir.join("_SUCCESS")
    }
}

/// Every committed `jobs` row's key, repeats kept (what a reader of the committed state sees).
fn committed_rows(dir: &Path) -> Vec<u128> {
    ResultsReader::open(dir)
        .unwrap()
        .jobs()
        .map(|r| r.unwrap().job_key)
        .collect()
}

/// The file names in each table folder equal the parts the manifests list.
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
}

fn first_part(dir: &Path, table: Table, prefix: &str) -> PathBuf {
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir.join(table.name()))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
        .collect();
    parts.sort();
    parts
        .into_iter()
        .next()
        .unwrap_or_else(|| panic!("no {prefix}* in {}/", table.name()))
}

/// The `done` column of `status` for `shard`: (planned, done, state).
fn status_row(out: &Out, shard: u32) -> (usize, usize, String) {
    for l in out.lines() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() >= 4 && f[0] == shard.to_string() {
            return (
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].to_string(),
            );
        }
    }
    panic!("status has no row for shard {shard}:\n{}", out.stdout);
}

#[test]
fn missing_shards_exit_5_list_the_array_to_rerun_and_write_no_success() {
    let s = setup("small.toml", 4);
    let planned = s.planned();
    assert!(
        planned.iter().all(|p| !p.is_empty()),
        "every shard has jobs"
    );
    let total: usize = planned.iter().map(BTreeSet::len).sum();
    assert_eq!(total, 66);

    // Nothing run yet: every shard is missing.
    let c = s.collect();
    assert_eq!(c.code, 5, "{}{}", c.stdout, c.stderr);
    assert!(c.has_line(&format!(
        "{}: 0 of 66 planned jobs committed, 4 shards",
        s.dir.display()
    )));
    assert_eq!(
        c.sbatch_lines(),
        [format!("sbatch --array=0-3 {}", s.script().display())]
    );

    s.run_shard(0, 4);
    s.run_shard(2, 4);
    // A marker from an earlier collect must not survive a folder that is now incomplete.
    std::fs::write(s.success(), "stale\n").unwrap();
    let c = s.collect();
    assert_eq!(c.code, 5, "{}{}", c.stdout, c.stderr);
    let done = planned[0].len() + planned[2].len();
    assert!(
        c.has_line(&format!(
            "{}: {done} of 66 planned jobs committed, 4 shards",
            s.dir.display()
        )),
        "{}",
        c.stdout
    );
    assert!(
        c.has_line(&format!(
            "incomplete shards (2 of 4): 1 (0/{}), 3 (0/{})",
            planned[1].len(),
            planned[3].len()
        )),
        "{}",
        c.stdout
    );
    assert_eq!(
        c.sbatch_lines(),
        [format!("sbatch --array=1,3 {}", s.script().display())]
    );
    assert!(!c.stdout.contains("more than once"), "{}", c.stdout);
    assert!(!s.success().exists(), "_SUCCESS on an incomplete folder");

    let st = s.status();
    assert_eq!(st.code, 0, "{}", st.stderr);
    assert_eq!(
        status_row(&st, 0),
        (planned[0].len(), planned[0].len(), "complete".into())
    );
    assert_eq!(status_row(&st, 1), (planned[1].len(), 0, "waiting".into()));
    assert!(
        st.has_line(&format!("totals: {done}/66 jobs committed")),
        "{}",
        st.stdout
    );

    // Running what collect asked for completes the folder.
    s.run_shard(1, 4);
    s.run_shard(3, 4);
    let c = s.collect();
    assert_eq!(c.code, 0, "{}{}", c.stdout, c.stderr);
    assert!(c.has_line(&format!(
        "{}: 66 of 66 planned jobs committed, 4 shards",
        s.dir.display()
    )));
    assert!(c.sbatch_lines().is_empty());
    assert_eq!(std::fs::read_to_string(s.success()).unwrap(), "66 jobs\n");
    let rows = committed_rows(&s.dir);
    assert_eq!(rows.len(), 66);
    let want: BTreeSet<u128> = planned.iter().flatten().copied().collect();
    assert_eq!(rows.into_iter().collect::<BTreeSet<_>>(), want);
}

#[test]
fn a_copied_part_file_is_not_committed_and_collect_removes_it() {
    let s = setup("small.toml", 2);
    s.run_shard(0, 2);
    s.run_shard(1, 2);
    // Copies of committed parts, as `cp`/rsync mishaps leave them: one named like a later part of the same
    // writer, others with names no writer uses. None is listed in a manifest, so none is committed.
    let strays = [
        (
            Table::Jobs,
            "part-shard-0-of-2-",
            "part-shard-0-of-2-000999.parquet",
        ),
        (
            Table::Curves,
            "part-shard-1-of-2-",
            "part-shard-1-of-2-000001 (copy).parquet",
        ),
        (Table::Signals, "part-shard-0-of-2-", "copy-of-part.parquet"),
    ];
    let mut planted = Vec::new();
    for (table, prefix, name) in strays {
        let from = first_part(&s.dir, table, prefix);
        let to = s.dir.join(table.name()).join(name);
        std::fs::copy(&from, &to).unwrap();
        planted.push(to);
    }
    // The committed state has each job once, whatever lies in the folder.
    assert_eq!(committed_rows(&s.dir).len(), 66);

    let c = s.collect();
    assert_eq!(c.code, 0, "{}{}", c.stdout, c.stderr);
    assert!(c.has_line(&format!(
        "{}: 66 of 66 planned jobs committed, 2 shards",
        s.dir.display()
    )));
    assert!(
        c.has_line("removed 3 crash leftovers (files no manifest lists; never counted or read):"),
        "{}",
        c.stdout
    );
    for p in &planted {
        assert!(!p.exists(), "{} was not removed", p.display());
        let rel = p.strip_prefix(&s.dir).unwrap().display().to_string();
        assert!(
            c.has_line(&format!("  {rel}")),
            "{rel} not listed:\n{}",
            c.stdout
        );
    }
    assert!(s.success().exists());
    // After collect, a glob over jobs/*.parquet (DuckDB, pyarrow) sees exactly the committed rows.
    assert_only_committed_files(&s.dir);
    let rows = committed_rows(&s.dir);
    assert_eq!(rows.len(), 66);
    assert_eq!(rows.iter().collect::<BTreeSet<_>>().len(), 66);
}

#[test]
fn jobs_committed_by_two_overlapping_writers_are_reported_and_block_success() {
    let s = setup("small.toml", 2);
    s.run_shard(0, 2);
    s.run_shard(1, 2);
    // A 3-shard run of the same study that ran at the same time elsewhere (so it did not see the 2-shard
    // commits) and whose shard 0 was then committed into this folder: its manifest and parts moved in.
    let other = s.dir.parent().unwrap().join("other");
    s.run_shard_into(&other, 0, 3);
    std::fs::copy(
        other.join("_manifest/shard-0-of-3.json"),
        s.dir.join("_manifest/shard-0-of-3.json"),
    )
    .unwrap();
    let mut moved = Vec::new();
    for table in Table::ALL {
        for e in std::fs::read_dir(other.join(table.name())).unwrap() {
            let e = e.unwrap();
            let to = s.dir.join(table.name()).join(e.file_name());
            std::fs::copy(e.path(), &to).unwrap();
            moved.push(to);
        }
    }
    let all: BTreeSet<u128> = s.planned().into_iter().flatten().collect();
    let twice = all.iter().filter(|k| *k % 3 == 0).count();
    assert!(twice > 0);
    assert_eq!(committed_rows(&s.dir).len(), 66 + twice);

    let c = s.collect();
    assert_eq!(c.code, 5, "{}{}", c.stdout, c.stderr);
    // Each planned job is there (counted once), but some twice: not complete, nothing to rerun.
    assert!(c.has_line(&format!(
        "{}: 66 of 66 planned jobs committed, 2 shards",
        s.dir.display()
    )));
    assert!(
        c.stdout
            .lines()
            .any(|l| l.starts_with(&format!("{twice} jobs are committed more than once"))),
        "{}",
        c.stdout
    );
    let twice_in_0_of_2 = all.iter().filter(|k| *k % 6 == 0).count();
    assert!(
        c.has_line(&format!(
            "doubly committed jobs by writer: shard-0-of-2 {twice_in_0_of_2}, shard-0-of-3 {twice}, shard-1-of-2 {}",
            twice - twice_in_0_of_2
        )),
        "{}",
        c.stdout
    );
    assert!(c.sbatch_lines().is_empty(), "{}", c.stdout);
    assert!(!c.stdout.contains("incomplete shards"), "{}", c.stdout);
    assert!(!s.success().exists());
    // An incomplete folder is left as it is: the other writer's files are still there.
    assert!(moved.iter().all(|p| p.exists()));
    let st = s.status();
    assert_eq!(st.code, 0);
    assert!(st.stdout.contains("shard-0-of-3 "), "{}", st.stdout);
}

/// Waits until writer `id` of `dir` has a commit with jobs in it; panics if `child` exits first.
fn wait_for_writer_commit(child: &mut std::process::Child, dir: &Path, id: &str) {
    let start = Instant::now();
    let path = dir.join("_manifest").join(format!("{id}.json"));
    loop {
        if let Ok(text) = std::fs::read_to_string(&path) {
            let m: serde_json::Value = serde_json::from_str(&text).unwrap();
            if m["committed_jobs"].as_u64().unwrap_or(0) > 0 {
                return;
            }
        }
        if let Some(st) = child.try_wait().unwrap() {
            panic!("the shard exited ({st}) before its first commit");
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no commit in 120 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn crash_leftovers_are_ignored_while_incomplete_and_cleaned_when_complete() {
    let s = setup("big.toml", 2);
    let planned = s.planned();
    let total = planned[0].len() + planned[1].len();
    assert_eq!(total, 15_200);
    s.run_shard(0, 2);

    // Shard 1 is SIGKILLed after a few commits, like a task whose node died.
    let mut child = std::process::Command::new(BIN)
        .arg("run")
        .arg(&s.study)
        .args(["--shard", "1/2", "--threads", "1", "--commit-every", "0.01"])
        .args(["--progress", "none", "--out"])
        .arg(&s.dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The engine takes 4096 jobs per chunk, so shard 1 (7,622 jobs) commits about half at its first commit.
    wait_for_writer_commit(&mut child, &s.dir, "shard-1-of-2");
    child.kill().unwrap();
    let st = child.wait().unwrap();
    assert!(
        st.code().is_none(),
        "shard 1 finished before the kill: {st}"
    );
    let lock1 = s.dir.join("_lock.shard-1-of-2");
    assert!(lock1.exists(), "the killed shard left its lock");
    let before: BTreeSet<u128> = committed_rows(&s.dir).into_iter().collect();
    let done1 = before.iter().filter(|k| *k % 2 == 1).count();
    assert!(done1 > 0 && done1 < planned[1].len(), "{done1}");

    // More leftovers, in the namespace of the complete shard 0 and of a writer that crashed before its
    // first commit: a stale lock of the dead PID, a half-written part, a staged part never committed, a
    // half-written temporary manifest.
    let dead_lock = std::fs::read_to_string(&lock1).unwrap();
    let part0 = first_part(&s.dir, Table::Jobs, "part-shard-0-of-2-");
    let bytes = std::fs::read(&part0).unwrap();
    let staging0 = s.dir.join("_staging/shard-0-of-2");
    let staging7 = s.dir.join("_staging/shard-7-of-8");
    std::fs::create_dir_all(&staging0).unwrap();
    std::fs::create_dir_all(&staging7).unwrap();
    let planted = [
        (
            s.dir.join("_lock.shard-0-of-2"),
            dead_lock.as_bytes().to_vec(),
        ),
        (
            s.dir.join("_lock.shard-7-of-8"),
            dead_lock.as_bytes().to_vec(),
        ),
        (
            s.dir.join("jobs/part-shard-0-of-2-000999.parquet"),
            bytes[..bytes.len() / 3].to_vec(),
        ),
        (
            staging0.join("part-shard-0-of-2-000998.parquet"),
            bytes.clone(),
        ),
        (
            staging7.join("part-shard-7-of-8-000001.parquet"),
            bytes[..100].to_vec(),
        ),
        (
            s.dir.join("_manifest/.shard-0-of-2.json.tmp"),
            b"{\"format\": \"ilc-".to_vec(),
        ),
    ];
    for (p, b) in &planted {
        std::fs::write(p, b).unwrap();
    }

    // Incomplete: exit 5, shard 1 partial, nothing touched (a task might still be writing).
    let c = s.collect();
    assert_eq!(c.code, 5, "{}{}", c.stdout, c.stderr);
    let done = planned[0].len() + done1;
    assert!(
        c.has_line(&format!(
            "{}: {done} of {total} planned jobs committed, 2 shards",
            s.dir.display()
        )),
        "{}",
        c.stdout
    );
    assert!(c.has_line(&format!(
        "incomplete shards (1 of 2): 1 ({done1}/{})",
        planned[1].len()
    )));
    assert_eq!(
        c.sbatch_lines(),
        [format!("sbatch --array=1 {}", s.script().display())]
    );
    assert!(!s.success().exists());
    for (p, _) in &planted {
        assert!(
            p.exists(),
            "collect touched {} in an incomplete folder",
            p.display()
        );
    }
    assert!(lock1.exists());
    let st = s.status();
    assert_eq!(st.code, 0);
    assert_eq!(
        status_row(&st, 1),
        (planned[1].len(), done1, "partial".into())
    );

    // The rerun resumes: the stale lock is taken over and the committed jobs are skipped.
    let r = s.run_shard(1, 2);
    assert!(
        r.stderr.contains(&format!(
            "shard 1/2: {} jobs, {done1} already committed, {} to run",
            planned[1].len(),
            planned[1].len() - done1
        )),
        "{}",
        r.stderr
    );
    let c = s.collect();
    assert_eq!(c.code, 0, "{}{}", c.stdout, c.stderr);
    assert!(c.has_line(&format!(
        "{}: {total} of {total} planned jobs committed, 2 shards",
        s.dir.display()
    )));
    // Every planted file is gone: the locks taken over and released, the rest removed and listed.
    for (p, _) in &planted {
        assert!(!p.exists(), "{} survived collect", p.display());
    }
    for rel in [
        "jobs/part-shard-0-of-2-000999.parquet",
        "_staging/shard-0-of-2/part-shard-0-of-2-000998.parquet",
        "_staging/shard-7-of-8/part-shard-7-of-8-000001.parquet",
        "_manifest/.shard-0-of-2.json.tmp",
    ] {
        assert!(
            c.has_line(&format!("  {rel}")),
            "{rel} not listed:\n{}",
            c.stdout
        );
    }
    assert!(
        !staging7.exists(),
        "the empty staging folder of a writer with no commit"
    );
    let locks: Vec<String> = std::fs::read_dir(&s.dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("_lock") || n.starts_with(".lock"))
        .collect();
    assert!(locks.is_empty(), "locks left: {locks:?}");
    assert!(s.success().exists());
    assert_only_committed_files(&s.dir);
    // Nothing committed was lost, nothing doubled.
    let rows = committed_rows(&s.dir);
    assert_eq!(rows.len(), total);
    let after: BTreeSet<u128> = rows.into_iter().collect();
    assert!(before.is_subset(&after));
    assert_eq!(after, planned.iter().flatten().copied().collect());
}

#[test]
fn collect_and_status_of_a_missing_path_or_a_file_are_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("notes.txt");
    std::fs::write(&file, "keep me").unwrap();
    let missing = tmp.path().join("no-such-results");
    for cmd in ["collect", "status"] {
        let out = ilc(&[cmd.as_ref(), missing.as_os_str()]);
        assert_eq!(out.code, 2, "{cmd} of a missing folder:\n{}", out.stderr);
        assert!(out.stderr.contains("no such folder"), "{}", out.stderr);
        let out = ilc(&[cmd.as_ref(), file.as_os_str()]);
        assert_eq!(out.code, 2, "{cmd} of a file:\n{}", out.stderr);
        assert!(out.stderr.contains("is not a folder"), "{}", out.stderr);
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep me");
}

/// `status` after a data file the study reads was edited: the folder's jobs are those of the old
/// data, and `status` says so instead of silently listing the new data's jobs as missing.
#[test]
fn status_warns_when_a_data_file_changed_since_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().canonicalize().unwrap();
    let study = root.join("study.toml");
    std::fs::write(
        &study,
        "[study]\nname = \"data\"\n[sampling]\ndt = 0.05\nsamples = 5\n[[plants]]\nname = \"m\"\n\
         kind = \"markov\"\ndt = 0.05\npath = \"h.csv\"\n[[references]]\nname = \"s\"\nkind = \"sine\"\n\
         amplitude = 1\nfrequency = \"5 rad/s\"\n[[laws]]\nlaw = \"p-type\"\ngains.lp1 = [0.5, 0.8]\n\
         [run]\nmax_trials = 4\n",
    )
    .unwrap();
    let h = root.join("h.csv");
    std::fs::write(&h, "0.5\n0.25\n0.125\n0.0625\n0.03125\n").unwrap();
    let dir = root.join("results");
    let o = ilc(&[
        "slurm".as_ref(),
        study.as_os_str(),
        "--shards".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        dir.as_os_str(),
    ]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
    let o = ilc(&[
        "run".as_ref(),
        study.as_os_str(),
        "--shard".as_ref(),
        "0/1".as_ref(),
        "--out".as_ref(),
        dir.as_os_str(),
        "--progress".as_ref(),
        "none".as_ref(),
    ]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let before = ilc(&["status".as_ref(), dir.as_os_str()]);
    assert_eq!(before.code, 0, "{}{}", before.stdout, before.stderr);
    assert!(!before.stderr.contains("changed"), "{}", before.stderr);
    std::fs::write(&h, "0.5\n0.25\n0.125\n0.0625\n0.04\n").unwrap();
    let after = ilc(&["status".as_ref(), dir.as_os_str()]);
    assert!(
        after.stderr.contains("data files the study reads")
            && after.stderr.contains("changed since the run"),
        "{}",
        after.stderr
    );
}
