//! Several writers in one results folder (the array tasks of a Slurm job, one per shard): each writes its
//! own namespace (manifest, lock, staging folder, part names), the folder's committed state is the union,
//! a writer opening under another shard count skips whatever any writer committed, `--fresh` and
//! compaction refuse while another writer runs, and compaction merges everything into `main`.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::{Arc, Barrier};

use common::{record, small_options, spec};
use ilc_store::{
    compact, read_manifest, recover_all, shard_writer_id, CurveRows, JobRow, OpenMode,
    ResultsReader, ResultsWriter, SignalLayout, SignalRows, StoreError, Table,
};

const SISO: SignalLayout = SignalLayout::SISO;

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

fn expected(keys: impl IntoIterator<Item = u128>) -> Tables {
    let recs: Vec<_> = keys.into_iter().map(|k| record(k, SISO)).collect();
    (
        recs.iter().map(|r| r.job.clone()).collect(),
        recs.iter().filter_map(|r| r.curve.clone()).collect(),
        recs.iter().flat_map(|r| r.signals.clone()).collect(),
    )
}

fn open_shard(
    dir: &Path,
    i: u64,
    n: u64,
) -> ilc_store::Result<(ResultsWriter, ilc_store::OpenReport)> {
    ResultsWriter::open_as(
        dir,
        spec("s", SISO),
        OpenMode::Resume,
        small_options(),
        &shard_writer_id(i, n),
    )
}

/// Run shard `i` of `n` over keys `0..total` like the engine does: skip committed keys, commit every
/// `per_commit` jobs; stop after `limit` jobs (a task killed by its time limit) if given.
fn run_shard(
    dir: &Path,
    i: u64,
    n: u64,
    total: u128,
    per_commit: usize,
    limit: Option<usize>,
) -> usize {
    let (mut w, _) = open_shard(dir, i, n).unwrap();
    let mut done = 0;
    for k in (0..total).filter(|k| k % u128::from(n) == u128::from(i)) {
        if w.is_committed(k) {
            continue;
        }
        if limit.is_some_and(|l| done >= l) {
            w.commit().unwrap();
            return done;
        }
        w.push(record(k, SISO)).unwrap();
        done += 1;
        if done % per_commit == 0 {
            w.commit().unwrap();
        }
    }
    w.finish().unwrap();
    done
}

fn job_keys(dir: &Path) -> Vec<u128> {
    let mut keys: Vec<u128> = ResultsReader::open(dir)
        .unwrap()
        .jobs()
        .map(|r| r.unwrap().job_key)
        .collect();
    keys.sort_unstable();
    keys
}

/// Files in the table folders that the union manifest does not list.
fn unlisted(dir: &Path) -> Vec<String> {
    let m = read_manifest(dir).unwrap().unwrap();
    let mut out = Vec::new();
    for t in Table::ALL {
        let listed: BTreeSet<String> = m.parts(t).iter().map(|p| p.file.clone()).collect();
        for e in std::fs::read_dir(dir.join(t.name())).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            if !listed.contains(&name) {
                out.push(format!("{}/{name}", t.name()));
            }
        }
    }
    out
}

#[test]
fn four_shards_commit_concurrently_into_one_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let total = 200u128;
    let n = 4u64;
    // All writers open the brand-new folder at the same moment, then commit interleaved.
    let barrier = Arc::new(Barrier::new(n as usize));
    let handles: Vec<_> = (0..n)
        .map(|i| {
            let dir = dir.clone();
            let barrier = Arc::clone(&barrier);
            std::thread::spawn(move || {
                barrier.wait();
                run_shard(&dir, i, n, total, 3, None)
            })
        })
        .collect();
    let done: usize = handles.into_iter().map(|h| h.join().unwrap()).sum();
    assert_eq!(done, total as usize);
    assert_eq!(read_sorted(&dir), expected(0..total));
    let r = ResultsReader::open(&dir).unwrap();
    let ids: Vec<&str> = r.writers().iter().map(|(id, _)| id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "shard-0-of-4",
            "shard-1-of-4",
            "shard-2-of-4",
            "shard-3-of-4"
        ]
    );
    for (id, keys) in r.committed_keys_by_writer().unwrap() {
        let (i, _) = ilc_store::parse_shard_writer_id(&id).unwrap();
        assert_eq!(keys.len(), 50, "{id}");
        assert!(
            keys.iter().all(|k| k % 4 == u128::from(i)),
            "{id} committed another shard's key"
        );
    }
    // Every part name carries its writer's id, nothing else is in the table folders, locks are released.
    for t in Table::ALL {
        for p in r.manifest().parts(t) {
            assert!(p.file.starts_with("part-shard-"), "{}", p.file);
        }
    }
    assert!(unlisted(&dir).is_empty(), "{:?}", unlisted(&dir));
    let locks: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("_lock"))
        .collect();
    assert!(locks.is_empty(), "{locks:?}");
    // A resumed shard skips everything.
    let (w, report) = open_shard(&dir, 2, 4).unwrap();
    assert_eq!(report.resumed_jobs, total as u64);
    drop(w);
}

#[test]
fn a_second_process_of_the_same_shard_is_refused_but_other_shards_are_not() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (_a, _) = open_shard(&dir, 0, 2).unwrap();
    let err = open_shard(&dir, 0, 2).unwrap_err();
    match &err {
        StoreError::LockHeld { writer, .. } => assert_eq!(writer, "shard-0-of-2"),
        other => panic!("expected LockHeld, got {other}"),
    }
    assert!(err.to_string().contains("shard-0-of-2"), "{err}");
    let (_b, _) = open_shard(&dir, 1, 2).unwrap();
    // The unsharded writer is a namespace of its own too.
    let (_m, _) =
        ResultsWriter::open(&dir, spec("s", SISO), OpenMode::Resume, small_options()).unwrap();
}

#[test]
fn resharding_three_shards_then_two_leaves_no_duplicates_and_nothing_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let total = 90u128;
    // Three shards start; shard 0 finishes, shard 1 is cut off after 7 jobs, shard 2 never runs.
    assert_eq!(run_shard(&dir, 0, 3, total, 4, None), 30);
    assert_eq!(run_shard(&dir, 1, 3, total, 4, Some(7)), 7);
    assert_eq!(job_keys(&dir).len(), 37);
    // The rest is run as two shards: each skips what the 3-shard writers committed.
    let (w, report) = open_shard(&dir, 0, 2).unwrap();
    assert_eq!(report.resumed_jobs, 37);
    drop(w);
    let ran = run_shard(&dir, 0, 2, total, 5, None) + run_shard(&dir, 1, 2, total, 5, None);
    assert_eq!(ran, 90 - 37);
    let keys = job_keys(&dir);
    assert_eq!(
        keys,
        (0..total).collect::<Vec<_>>(),
        "no duplicates, nothing missing"
    );
    assert_eq!(read_sorted(&dir), expected(0..total));
    // Compaction merges all four writers into `main`; the result is unchanged and readable.
    let rep = compact(&dir, "0.1.0-test", &small_options()).unwrap();
    assert!(rep.files_before[0] >= 4, "{:?}", rep.files_before);
    let r = ResultsReader::open(&dir).unwrap();
    let ids: Vec<&str> = r.writers().iter().map(|(id, _)| id.as_str()).collect();
    assert_eq!(ids, ["main"]);
    assert!(r
        .manifest()
        .parts(Table::Jobs)
        .iter()
        .all(|p| !p.file.starts_with("part-shard")));
    assert_eq!(read_sorted(&dir), expected(0..total));
    assert!(unlisted(&dir).is_empty(), "{:?}", unlisted(&dir));
    // A shard rerun after compaction still skips everything and writes nothing new.
    assert_eq!(run_shard(&dir, 1, 3, total, 4, None), 0);
    assert_eq!(read_sorted(&dir), expected(0..total));
}

#[test]
fn a_writer_absorbed_by_compaction_continues_without_reusing_part_names() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    // Shard 0 of 2 commits half of its keys, compaction absorbs it, then it runs again and finishes.
    run_shard(&dir, 0, 2, 40, 2, Some(6));
    let mut o = small_options();
    o.target_part_rows = 1_000_000;
    compact(&dir, "t", &o).unwrap();
    assert_eq!(run_shard(&dir, 0, 2, 40, 2, None), 14);
    assert_eq!(run_shard(&dir, 1, 2, 40, 2, None), 20);
    assert_eq!(read_sorted(&dir), expected(0..40));
    let m = read_manifest(&dir).unwrap().unwrap();
    let names: Vec<&str> = m
        .parts(Table::Jobs)
        .iter()
        .map(|p| p.file.as_str())
        .collect();
    let unique: BTreeSet<&str> = names.iter().copied().collect();
    assert_eq!(names.len(), unique.len(), "{names:?}");
}

#[test]
fn fresh_compact_and_recover_all_refuse_while_another_writer_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    run_shard(&dir, 0, 2, 20, 3, None);
    let (running, _) = open_shard(&dir, 1, 2).unwrap();
    let fresh = ResultsWriter::open(&dir, spec("s", SISO), OpenMode::Fresh, small_options());
    assert!(
        matches!(&fresh, Err(StoreError::LockHeld { writer, .. }) if writer == "shard-1-of-2"),
        "{:?}",
        fresh.err()
    );
    assert!(matches!(
        compact(&dir, "t", &small_options()),
        Err(StoreError::LockHeld { .. })
    ));
    assert!(matches!(
        recover_all(&dir, "t"),
        Err(StoreError::LockHeld { .. })
    ));
    // Nothing was discarded.
    assert_eq!(
        job_keys(&dir),
        (0..20).filter(|k| k % 2 == 0).collect::<Vec<_>>()
    );
    drop(running);
    // A shard may not start the folder over...
    let err = ResultsWriter::open_as(
        &dir,
        spec("s", SISO),
        OpenMode::Fresh,
        small_options(),
        "shard-0-of-2",
    )
    .unwrap_err();
    assert!(
        matches!(err, StoreError::FreshNeedsMainWriter { .. }),
        "{err}"
    );
    assert!(err.to_string().contains("without --shard"), "{err}");
    // ...but the main writer can, once nobody runs: every writer's results go.
    let (w, report) =
        ResultsWriter::open(&dir, spec("other", SISO), OpenMode::Fresh, small_options()).unwrap();
    assert_eq!(report.discarded_jobs, 10);
    assert!(w.committed_keys().is_empty());
    drop(w);
    assert!(job_keys(&dir).is_empty());
    assert!(unlisted(&dir).is_empty(), "{:?}", unlisted(&dir));
}

#[test]
fn writers_of_different_studies_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    run_shard(&dir, 0, 2, 10, 3, None);
    let err = ResultsWriter::open_as(
        &dir,
        spec("another", SISO),
        OpenMode::Resume,
        small_options(),
        "shard-1-of-2",
    )
    .unwrap_err();
    assert!(matches!(err, StoreError::WritersDisagree { .. }), "{err}");
    assert!(err.to_string().contains("shard-0-of-2"), "{err}");
}

#[test]
fn a_crashed_writer_cleans_only_its_own_leftovers() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    run_shard(&dir, 0, 2, 20, 3, None);
    // Leftovers: an uncommitted part of shard 1 in the table folder and in its staging folder, and a stray
    // part-looking file of shard 0.
    let (w1, _) = open_shard(&dir, 1, 2).unwrap();
    drop(w1);
    let bytes =
        std::fs::read(&ResultsReader::open(&dir).unwrap().part_paths(Table::Jobs)[0]).unwrap();
    let own = dir.join("jobs/part-shard-1-of-2-000099.parquet");
    let staged = dir.join("_staging/shard-1-of-2/part-shard-1-of-2-000098.parquet");
    let other = dir.join("jobs/part-shard-0-of-2-000099.parquet");
    for p in [&own, &staged, &other] {
        std::fs::write(p, &bytes).unwrap();
    }
    let (w1, report) = open_shard(&dir, 1, 2).unwrap();
    assert!(
        report.recovery.removed.contains(&own),
        "{:?}",
        report.recovery
    );
    assert!(
        report.recovery.removed.contains(&staged),
        "{:?}",
        report.recovery
    );
    assert!(other.exists(), "another writer's file was touched");
    drop(w1);
    // collect's clean-up (all locks held) removes the rest.
    let rec = recover_all(&dir, "t").unwrap();
    assert!(rec.removed.contains(&other), "{rec:?}");
    assert!(unlisted(&dir).is_empty());
    assert_eq!(
        job_keys(&dir),
        (0..20).filter(|k| k % 2 == 0).collect::<Vec<_>>()
    );
}
