//! Resume and crash recovery: exactly the committed jobs come back; leftovers of a crash (temporary files,
//! garbage or truncated part files, unlisted parts) are cleaned up and never read; a commit that fails
//! leaves the previous commit intact and the jobs pending.

mod common;

use std::collections::{BTreeSet, HashSet};
use std::path::Path;

use common::{record, small_options, spec};
use ilc_store::layout::{manifest_path, staging_dir, table_dir};
use ilc_store::{OpenMode, ResultsReader, ResultsWriter, SignalLayout, StoreError, Table};

const SISO: SignalLayout = SignalLayout::SISO;

fn open(dir: &Path) -> (ResultsWriter, ilc_store::OpenReport) {
    ResultsWriter::open(dir, spec("h", SISO), OpenMode::Resume, small_options()).unwrap()
}

/// A folder at `dir` with jobs `keys` pushed and committed by a writer that is then dropped.
fn committed(dir: &Path, keys: std::ops::Range<u128>) {
    let (mut w, _) = open(dir);
    for k in keys {
        w.push(record(k, SISO)).unwrap();
    }
    w.commit().unwrap();
}

fn counts(dir: &Path) -> (usize, usize, usize) {
    let r = ResultsReader::open(dir).unwrap();
    let jobs = r.jobs().collect::<Result<Vec<_>, _>>().unwrap().len();
    let curves: usize = r.curves().map(|x| x.unwrap().trials as usize).sum();
    let signals: usize = r.signals().map(|x| x.unwrap().t.len()).sum();
    (jobs, curves, signals)
}

fn expected_counts(keys: impl Iterator<Item = u128>) -> (usize, usize, usize) {
    let recs: Vec<_> = keys.map(|k| record(k, SISO)).collect();
    let curves = recs
        .iter()
        .filter_map(|r| r.curve.as_ref())
        .map(|c| c.trials as usize)
        .sum();
    let signals = recs
        .iter()
        .flat_map(|r| &r.signals)
        .map(|s| s.t.len())
        .sum();
    (recs.len(), curves, signals)
}

#[test]
fn resume_returns_exactly_the_committed_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (mut w, report) = open(&dir);
    assert!(report.created);
    for k in 0..20 {
        w.push(record(k, SISO)).unwrap();
    }
    let c = w.commit().unwrap();
    assert_eq!((c.jobs, c.committed_jobs), (20, 20));
    for k in 20..25 {
        w.push(record(k, SISO)).unwrap();
    }
    assert_eq!(w.pending_jobs(), 5);
    drop(w); // a run stopped without committing its last jobs

    let (mut w, report) = open(&dir);
    assert!(!report.created);
    assert_eq!(report.resumed_jobs, 20);
    assert_eq!(w.committed_keys(), &(0..20).collect::<HashSet<u128>>());
    assert!(matches!(
        w.push(record(3, SISO)),
        Err(StoreError::DuplicateJob { .. })
    ));
    for k in 20..25 {
        assert!(!w.is_committed(k));
        w.push(record(k, SISO)).unwrap();
    }
    w.finish().unwrap();
    let r = ResultsReader::open(&dir).unwrap();
    assert_eq!(
        r.committed_keys().unwrap(),
        (0..25).collect::<BTreeSet<u128>>()
    );
    assert_eq!(counts(&dir), expected_counts(0..25));
    assert_eq!(r.manifest().committed_jobs, 25);
}

#[test]
fn garbage_truncated_and_temporary_leftovers_are_cleaned_and_never_read() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    committed(&dir, 0..12);
    let committed = expected_counts(0..12);
    let jobs_dir = table_dir(&dir, Table::Jobs);
    let curves_dir = table_dir(&dir, Table::Curves);
    let real_part = ResultsReader::open(&dir).unwrap().part_paths(Table::Jobs)[0].clone();
    let bytes = std::fs::read(&real_part).unwrap();
    // What a crash (or a stray copy) can leave behind:
    let leftovers = [
        (
            jobs_dir.join("part-000900.parquet"),
            b"PAR1 this is not parquet".to_vec(),
        ),
        (
            jobs_dir.join("part-000901.parquet"),
            bytes[..bytes.len() / 2].to_vec(),
        ),
        (jobs_dir.join(".part-000902.parquet.tmp"), bytes.clone()), // complete, valid, but never committed
        (
            curves_dir.join(".part-000903.parquet.tmp"),
            b"half a part".to_vec(),
        ),
        // Written in staging, never committed; and an interrupted write there.
        (staging_dir(&dir).join("part-000904.parquet"), bytes.clone()),
        (
            staging_dir(&dir).join("part-000905.parquet"),
            bytes[..100].to_vec(),
        ),
        (
            table_dir(&dir, Table::Signals).join("stray.txt"),
            b"x".to_vec(),
        ),
        (
            dir.join("_manifest").join(".manifest.json.tmp"),
            b"{\"format\": \"ilc-swe".to_vec(),
        ),
    ];
    for (path, content) in &leftovers {
        std::fs::write(path, content).unwrap();
    }
    // A reader uses only what the manifest lists, before any cleanup.
    assert_eq!(counts(&dir), committed);

    let (w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, 12);
    let removed: BTreeSet<_> = report.recovery.removed.iter().cloned().collect();
    for (path, _) in &leftovers {
        assert!(
            removed.contains(path),
            "{} not reported removed: {removed:?}",
            path.display()
        );
        assert!(!path.exists(), "{} still there", path.display());
    }
    assert!(real_part.exists());
    drop(w);
    assert_eq!(counts(&dir), committed);
}

#[test]
fn a_part_committed_but_not_yet_renamed_is_rolled_forward() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    committed(&dir, 0..9);
    // Simulate a crash after the manifest commit but before the rename of the new parts.
    let reader = ResultsReader::open(&dir).unwrap();
    let mut moved = Vec::new();
    for table in Table::ALL {
        for path in reader.part_paths(table) {
            let staged = staging_dir(&dir).join(path.file_name().unwrap());
            std::fs::rename(&path, &staged).unwrap();
            moved.push(path);
        }
    }
    assert_eq!(
        counts(&dir),
        expected_counts(0..9),
        "readers find committed parts still in staging"
    );
    let (w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, 9);
    assert_eq!(report.recovery.rolled_forward.len(), moved.len());
    assert!(moved.iter().all(|p| p.exists()));
    drop(w);
    assert_eq!(counts(&dir), expected_counts(0..9));
}

#[test]
fn a_failed_commit_keeps_the_previous_commit_and_the_pending_jobs() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (mut w, _) = open(&dir);
    for k in 0..5 {
        w.push(record(k, SISO)).unwrap();
    }
    w.commit().unwrap();
    for k in 5..10 {
        w.push(record(k, SISO)).unwrap();
    }
    // The curves part cannot be created: a folder sits where its staging file would go (the jobs part,
    // written first, succeeds and must be cleaned away).
    let blocker = staging_dir(&dir).join(format!("part-{:06}.parquet", w.manifest().next_part + 1));
    std::fs::create_dir(&blocker).unwrap();
    let err = w.commit().unwrap_err();
    assert!(matches!(err, StoreError::Io { .. }), "{err}");
    assert!(err.to_string().contains("part-"), "{err}");
    assert_eq!(w.pending_jobs(), 5);
    std::fs::remove_dir(&blocker).unwrap();
    let leftover_tmp: Vec<_> = std::fs::read_dir(staging_dir(&dir))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        leftover_tmp.is_empty(),
        "failed commit left {leftover_tmp:?}"
    );
    assert_eq!(
        ResultsReader::open(&dir).unwrap().manifest().committed_jobs,
        5
    );

    // The manifest cannot be replaced: its folder is replaced by a file.
    let mdir = dir.join("_manifest");
    let saved = tmp.path().join("saved-manifest");
    std::fs::rename(&mdir, &saved).unwrap();
    std::fs::write(&mdir, b"not a folder").unwrap();
    assert!(w.commit().is_err());
    assert_eq!(w.pending_jobs(), 5);
    std::fs::remove_file(&mdir).unwrap();
    std::fs::rename(&saved, &mdir).unwrap();

    // Once the disk is usable again, the retry commits everything.
    let c = w.commit().unwrap();
    assert_eq!((c.jobs, c.committed_jobs), (5, 10));
    drop(w);
    assert_eq!(counts(&dir), expected_counts(0..10));
    let (_w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, 10);
    assert!(
        report.recovery.removed.is_empty(),
        "{:?}",
        report.recovery.removed
    );
}

#[test]
fn a_damaged_committed_part_is_reported_with_its_path() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    committed(&dir, 0..6);
    let part = ResultsReader::open(&dir).unwrap().part_paths(Table::Jobs)[0].clone();
    let bytes = std::fs::read(&part).unwrap();
    std::fs::write(&part, &bytes[..bytes.len() - 10]).unwrap();
    let err =
        ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, small_options()).unwrap_err();
    assert!(
        matches!(err, StoreError::CommittedPartDamaged { .. }),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains(&part.display().to_string()) && msg.contains("--fresh"),
        "{msg}"
    );
    // The reader reports an error too, rather than returning partial data or panicking.
    let read: Result<Vec<_>, _> = ResultsReader::open(&dir).unwrap().jobs().collect();
    assert!(read.is_err());
    // A damaged manifest is a typed error naming it.
    std::fs::write(manifest_path(&dir), b"{ not json").unwrap();
    let err =
        ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, small_options()).unwrap_err();
    assert!(matches!(err, StoreError::CorruptManifest { .. }), "{err}");
    // ... which --fresh may replace, because the folder is still recognisably ours.
    let (w, report) =
        ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Fresh, small_options()).unwrap();
    assert_eq!(report.resumed_jobs, 0);
    // The old parts are removed on a thread of their own: gone once the writer is.
    drop(w);
    assert!(!part.exists());
}

#[test]
fn a_commit_that_fails_after_its_commit_point_is_still_committed_and_finished_on_open() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (mut w, _) = open(&dir);
    for k in 0..7 {
        w.push(record(k, SISO)).unwrap();
    }
    // The manifest can be written but the parts cannot be moved into the curves folder.
    let curves_dir = table_dir(&dir, Table::Curves);
    std::fs::remove_dir(&curves_dir).unwrap();
    std::fs::write(&curves_dir, b"not a folder").unwrap();
    assert!(w.commit().is_err());
    assert_eq!(
        w.pending_jobs(),
        0,
        "the jobs are committed: the manifest lists them"
    );
    assert!(w.is_committed(3));
    drop(w);
    std::fs::remove_file(&curves_dir).unwrap();
    std::fs::create_dir(&curves_dir).unwrap();
    assert_eq!(
        counts(&dir),
        expected_counts(0..7),
        "readers find the parts in staging"
    );
    let (_w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, 7);
    assert!(!report.recovery.rolled_forward.is_empty());
    assert_eq!(counts(&dir), expected_counts(0..7));
}

#[test]
fn the_writer_commits_by_itself_when_buffers_fill() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let opts = ilc_store::WriterOptions {
        auto_commit_rows: 10,
        ..small_options()
    };
    let (mut w, _) = ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, opts).unwrap();
    for k in 0..25 {
        w.push(record(k, SISO)).unwrap();
    }
    assert!(w.pending_jobs() < 10, "{} jobs pending", w.pending_jobs());
    let committed = w.committed_keys().len();
    assert!(committed >= 16, "{committed}");
    drop(w);
    let (_w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, committed as u64);
}

#[test]
fn the_writer_commits_by_itself_when_enough_jobs_are_pending() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let opts = ilc_store::WriterOptions {
        auto_commit_rows: 1_000_000,
        auto_commit_jobs: 8,
        ..small_options()
    };
    let (mut w, _) = ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, opts).unwrap();
    for k in 0..20 {
        w.push(record(k, SISO)).unwrap();
    }
    assert_eq!(w.pending_jobs(), 4);
    assert_eq!(w.committed_keys().len(), 16);
    drop(w);
    let (_w, report) = open(&dir);
    assert_eq!(report.resumed_jobs, 16);
}

#[test]
fn summary_counts_match_the_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (mut w, _) = open(&dir);
    let recs: Vec<_> = (0..53).map(|k| record(k, SISO)).collect();
    for r in &recs {
        w.push(r.clone()).unwrap();
    }
    w.finish().unwrap();
    let s = ResultsReader::open(&dir).unwrap().summary().unwrap();
    let count =
        |f: &dyn Fn(&ilc_store::JobRow) -> bool| recs.iter().filter(|r| f(&r.job)).count() as u64;
    assert_eq!(s.jobs, 53);
    assert_eq!(s.failed, count(&|j| j.error.is_some()));
    assert_eq!(s.converged, count(&|j| j.error.is_none() && j.converged));
    assert_eq!(
        s.diverged,
        count(&|j| j.error.is_none() && !j.converged && j.diverged)
    );
    assert_eq!(s.failed + s.converged + s.diverged + s.undecided, 53);
    assert_eq!(s.theorem_holds, count(&|j| j.theorem_holds == Some(true)));
    assert_eq!(s.theorem_unknown, count(&|j| j.theorem_holds.is_none()));
    assert_eq!(
        s.violations,
        recs.iter()
            .map(|r| u64::from(r.job.violations.unwrap_or(0)))
            .sum::<u64>()
    );
    assert_eq!(s.by_termination.values().sum::<u64>(), 53);
    assert_eq!(s.by_termination["ill_posed"], s.failed);
    let text = s.to_string();
    assert!(text.starts_with("53 jobs: "), "{text}");
}

#[test]
fn a_manifest_naming_a_part_outside_the_folder_is_corrupt_and_nothing_outside_is_touched() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    committed(&dir, 0..6);
    // A copy of a real part outside the results folder, where `jobs/../../outside.parquet` points.
    let part = ResultsReader::open(&dir).unwrap().part_paths(Table::Jobs)[0].clone();
    let outside = tmp.path().join("outside.parquet");
    std::fs::copy(&part, &outside).unwrap();
    let original = std::fs::read_to_string(manifest_path(&dir)).unwrap();
    let name = part.file_name().unwrap().to_str().unwrap();
    for bad in [
        "../../outside.parquet",
        "/etc/passwd",
        "sub/part-000001.parquet",
        "..",
    ] {
        let edited = original.replacen(&format!("\"{name}\""), &format!("{bad:?}"), 1);
        assert_ne!(edited, original);
        std::fs::write(manifest_path(&dir), &edited).unwrap();
        let err = ResultsReader::open(&dir).unwrap_err();
        assert!(matches!(err, StoreError::CorruptManifest { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains(&manifest_path(&dir).display().to_string())
                && msg.contains("jobs_parts[0].file")
                && msg.contains(bad),
            "{msg}"
        );
        let err = ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, small_options())
            .unwrap_err();
        assert!(matches!(err, StoreError::CorruptManifest { .. }), "{err}");
        assert!(ilc_store::compact(&dir, "t", &small_options()).is_err());
    }
    assert_eq!(
        std::fs::read(&outside).unwrap(),
        std::fs::read(&part).unwrap()
    );
    // --fresh still starts the folder over (it is recognisably ours), and leaves outside.parquet alone.
    let (w, report) =
        ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Fresh, small_options()).unwrap();
    assert_eq!(report.resumed_jobs, 0);
    drop(w);
    assert!(outside.exists());
}

#[test]
fn summary_refuses_missing_or_damaged_curves_and_signals_parts() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good");
    let (mut w, _) = open(&good);
    for k in 0..12 {
        w.push(record(k, SISO)).unwrap();
    }
    w.finish().unwrap();
    let reader = ResultsReader::open(&good).unwrap();
    let s = reader.summary().unwrap();
    assert_eq!(s.jobs, 12);
    assert!(s.curve_rows > 0 && s.signal_rows > 0, "{s:?}");
    let copy = |name: &str| {
        let dir = tmp.path().join(name);
        for entry in ["_manifest", "jobs", "curves", "signals"] {
            std::fs::create_dir_all(dir.join(entry)).unwrap();
            for f in std::fs::read_dir(good.join(entry)).unwrap() {
                let f = f.unwrap().path();
                std::fs::copy(&f, dir.join(entry).join(f.file_name().unwrap())).unwrap();
            }
        }
        dir
    };
    let first_part =
        |dir: &Path, table: Table| ResultsReader::open(dir).unwrap().part_paths(table)[0].clone();
    for table in [Table::Curves, Table::Signals, Table::Jobs] {
        // removed
        let dir = copy(&format!("{}-missing", table.name()));
        let part = first_part(&dir, table);
        std::fs::remove_file(&part).unwrap();
        let err = ResultsReader::open(&dir).unwrap().summary().unwrap_err();
        assert!(
            matches!(err, StoreError::CommittedPartDamaged { .. }),
            "{err}"
        );
        assert!(
            err.to_string().contains(&part.display().to_string())
                && err.to_string().contains("missing"),
            "{err}"
        );
        // truncated
        let dir = copy(&format!("{}-truncated", table.name()));
        let part = first_part(&dir, table);
        let bytes = std::fs::read(&part).unwrap();
        std::fs::write(&part, &bytes[..bytes.len() / 2]).unwrap();
        let err = ResultsReader::open(&dir).unwrap().summary().unwrap_err();
        assert!(
            matches!(err, StoreError::CommittedPartDamaged { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("bytes long"), "{err}");
        // same size, other rows: the part of another commit (or folder) put in its place
        let dir = copy(&format!("{}-other", table.name()));
        let part = first_part(&dir, table);
        let text = std::fs::read_to_string(manifest_path(&dir)).unwrap();
        let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
        let rows = &mut m[format!("{}_parts", table.name())][0]["rows"];
        *rows = (rows.as_u64().unwrap() + 1).into();
        if table == Table::Jobs {
            let jobs = &mut m["committed_jobs"];
            *jobs = (jobs.as_u64().unwrap() + 1).into();
        }
        let edited = serde_json::to_string_pretty(&m).unwrap();
        std::fs::write(manifest_path(&dir), edited).unwrap();
        let err = ResultsReader::open(&dir).unwrap().summary().unwrap_err();
        assert!(
            matches!(err, StoreError::CommittedPartDamaged { .. })
                && err.to_string().contains(&part.display().to_string())
                && err.to_string().contains("manifest recorded"),
            "{err}"
        );
    }
}
