//! SIGKILL a writing process at several points (mid-part, mid-manifest, mid-merge: wherever it happens to
//! be) and check after each kill that the folder holds exactly its committed jobs, each complete in every
//! table, that a resume continues from there, and that the final tables equal an uninterrupted run's.

mod common;

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use common::{record, small_options, spec};
use ilc_store::{
    CurveRows, JobRow, OpenMode, ResultsReader, ResultsWriter, SignalLayout, SignalRows,
    WriterOptions,
};

const DIR_ENV: &str = "ILC_STORE_KILL_TEST_DIR";
const TOTAL: u128 = 240;
const SISO: SignalLayout = SignalLayout::SISO;

fn options() -> WriterOptions {
    // Merge often, so kills also land inside merges.
    WriterOptions {
        merge_fan_in: 2,
        target_part_rows: 60,
        ..small_options()
    }
}

/// The writing process: commits every 3 jobs and says so on stdout. Run only as the child of the test below.
#[test]
#[ignore = "child process of sigkill_at_any_point_loses_only_uncommitted_work"]
fn child_writer_process() {
    let dir =
        std::env::var(DIR_ENV).expect("run by sigkill_at_any_point_loses_only_uncommitted_work");
    let (mut w, _) =
        ResultsWriter::open(&dir, spec("kill", SISO), OpenMode::Resume, options()).unwrap();
    for key in 0..TOTAL {
        if w.is_committed(key) {
            continue;
        }
        w.push(record(key, SISO)).unwrap();
        if key % 3 == 2 {
            let c = w.commit().unwrap();
            println!("committed {}", c.committed_jobs);
        }
    }
    w.finish().unwrap();
    println!("finished");
}

type Tables = (Vec<JobRow>, Vec<CurveRows>, Vec<SignalRows>);

fn read_sorted(dir: &Path) -> Tables {
    let r = ResultsReader::open(dir).unwrap();
    let mut jobs: Vec<JobRow> = r.jobs().collect::<Result<_, _>>().unwrap();
    let mut curves: Vec<CurveRows> = r.curves().collect::<Result<_, _>>().unwrap();
    let mut signals: Vec<SignalRows> = r.signals().collect::<Result<_, _>>().unwrap();
    jobs.sort_by_key(|j| j.job_key);
    curves.sort_by_key(|c| c.job_key);
    signals.sort_by_key(|s| (s.job_key, s.trial));
    (jobs, curves, signals)
}

fn expected(keys: &BTreeSet<u128>) -> Tables {
    let recs: Vec<_> = keys.iter().map(|&k| record(k, SISO)).collect();
    (
        recs.iter().map(|r| r.job.clone()).collect(),
        recs.iter().filter_map(|r| r.curve.clone()).collect(),
        recs.iter().flat_map(|r| r.signals.clone()).collect(),
    )
}

/// The folder holds exactly its committed jobs, each with all its rows; returns the committed keys.
fn check_consistent(dir: &Path) -> BTreeSet<u128> {
    let r = ResultsReader::open(dir).unwrap();
    let keys = r.committed_keys().unwrap();
    assert_eq!(
        keys.len() as u64,
        r.manifest().committed_jobs,
        "no job doubled"
    );
    assert_eq!(
        read_sorted(dir),
        expected(&keys),
        "committed jobs are complete and exact"
    );
    keys
}

fn run_child(dir: &Path, kill_after: Option<usize>) -> (u64, bool) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "child_writer_process",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(DIR_ENV, dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut last_committed = 0;
    let mut finished = false;
    let mut seen = 0;
    for line in BufReader::new(child.stdout.take().unwrap()).lines() {
        let line = line.unwrap();
        if let Some(n) = line.strip_prefix("committed ") {
            last_committed = n.parse().unwrap();
            seen += 1;
            if Some(seen) == kill_after {
                child.kill().unwrap(); // SIGKILL
                break;
            }
        }
        finished |= line == "finished";
    }
    let status = child.wait().unwrap();
    if kill_after.is_none() {
        assert!(status.success() && finished, "child failed: {status}");
    }
    (last_committed, finished)
}

#[test]
fn sigkill_at_any_point_loses_only_uncommitted_work() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let mut committed_before = 0;
    for kill_after in [1, 3, 8, 15, 25] {
        let (last_seen, finished) = run_child(&dir, Some(kill_after));
        assert!(!finished, "the child finished before the kill; raise TOTAL");
        // Straight after the kill, before any recovery: readers see a consistent committed state.
        let keys = check_consistent(&dir);
        assert!(
            keys.len() as u64 >= last_seen,
            "a reported commit was lost: {} < {last_seen}",
            keys.len()
        );
        assert!(
            keys.len() as u64 > committed_before,
            "the run made progress"
        );
        committed_before = keys.len() as u64;
        // Opening for writing cleans up and changes nothing committed.
        let (w, report) =
            ResultsWriter::open(&dir, spec("kill", SISO), OpenMode::Resume, options()).unwrap();
        assert_eq!(report.resumed_jobs, keys.len() as u64);
        assert!(
            report.took_over_lock.is_some(),
            "the killed child's lock is stale"
        );
        drop(w);
        assert_eq!(check_consistent(&dir), keys);
    }
    let (_, finished) = run_child(&dir, None);
    assert!(finished);
    let all: BTreeSet<u128> = (0..TOTAL).collect();
    assert_eq!(check_consistent(&dir), all);

    // The same tables as an uninterrupted run (in this process, one commit).
    let clean = tmp.path().join("clean");
    let (mut w, _) =
        ResultsWriter::open(&clean, spec("kill", SISO), OpenMode::Resume, options()).unwrap();
    for key in (0..TOTAL).rev() {
        w.push(record(key, SISO)).unwrap();
    }
    w.finish().unwrap();
    assert_eq!(read_sorted(&dir), read_sorted(&clean));
}
