//! Merging part files: tiered merging during a run keeps the file count small whatever the number of
//! commits; `compact` rewrites everything into few files sorted by (job, trial); neither loses, doubles or
//! changes a row, and a crash between a merge's commit and its clean-up is finished by the next open.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use common::{record, small_options, spec};
use ilc_store::layout::{staging_dir, table_dir};
use ilc_store::{
    compact, job_key_hex, CurveRows, JobRow, OpenMode, ResultsReader, ResultsWriter, SignalLayout,
    SignalRows, StoreError, Table, WriterOptions,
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

fn expected(n: u128) -> Tables {
    let recs: Vec<_> = (0..n).map(|k| record(k, SISO)).collect();
    (
        recs.iter().map(|r| r.job.clone()).collect(),
        recs.iter().filter_map(|r| r.curve.clone()).collect(),
        recs.iter().flat_map(|r| r.signals.clone()).collect(),
    )
}

/// Write `n` jobs in a scrambled order, committing every `per_commit`; returns the most part files each
/// table had after any commit, and each table's parts (file, rows) just before `finish`.
fn write_many(dir: &Path, n: u128, per_commit: u128) -> ([usize; 3], [Vec<(String, u64)>; 3]) {
    let (mut w, _) =
        ResultsWriter::open(dir, spec("c", SISO), OpenMode::Resume, small_options()).unwrap();
    let mut most = [0; 3];
    for i in 0..n {
        w.push(record((i * 53 + 7) % n, SISO)).unwrap();
        if i % per_commit == per_commit - 1 {
            w.commit().unwrap();
            for (m, t) in most.iter_mut().zip(Table::ALL) {
                *m = (*m).max(w.manifest().parts(t).len());
            }
        }
    }
    w.commit().unwrap();
    let before = Table::ALL.map(|t| {
        let parts = w.manifest().parts(t).iter();
        parts.map(|p| (p.file.clone(), p.rows)).collect()
    });
    w.finish().unwrap();
    (most, before)
}

#[test]
fn tiered_merging_bounds_the_file_count_and_keeps_every_row() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    // 100 commits of 2 jobs; fan-in 4, target 40 rows.
    let (most, before) = write_many(&dir, 200, 2);
    let r = ResultsReader::open(&dir).unwrap();
    let files: Vec<usize> = Table::ALL
        .iter()
        .map(|t| r.manifest().parts(*t).len())
        .collect();
    // Without merging each table would have up to 100 files. With it: full files (rows / target) plus at
    // most fan_in per size tier below the target (tiers of 4: [1,4), [4,16), [16,40)).
    let finish_rows = small_options().finish_merge_rows();
    assert_eq!(finish_rows, 10);
    let mut kept_any = false;
    for (i, t) in Table::ALL.into_iter().enumerate() {
        let rows = r.manifest().rows(t) as usize;
        let bound = rows.div_ceil(40) + 4 * 3;
        assert!(
            most[i] <= bound,
            "{t}: {} files during the run, bound {bound} ({rows} rows)",
            most[i]
        );
        // finish merges the parts below target / fan-in = 10 rows into one and leaves the others
        // as they were: the same files, fewer than fan-in of them per tier in [10, 40).
        let after: Vec<(String, u64)> = r
            .manifest()
            .parts(t)
            .iter()
            .map(|p| (p.file.clone(), p.rows))
            .collect();
        let (big, small): (Vec<_>, Vec<_>) = before[i].iter().partition(|p| p.1 >= finish_rows);
        for p in &big {
            assert!(after.contains(p), "{t}: finish rewrote {p:?}");
        }
        kept_any |= big.iter().any(|p| p.1 < 40);
        let merged = usize::from(small.len() >= 2);
        let left = if merged == 1 { 0 } else { small.len() };
        assert_eq!(after.len(), big.len() + merged + left, "{t}: {after:?}");
        assert!(
            after.iter().filter(|p| p.1 < finish_rows).count() <= 1,
            "{t}: {after:?}"
        );
        assert!(
            files[i] <= rows.div_ceil(40) + 3 * 2 + 1,
            "{t}: {} files after finish ({rows} rows)",
            files[i]
        );
    }
    // The layout exercises the rule: some part between 10 and 40 rows outlives finish.
    assert!(kept_any, "{before:?}");
    assert!(most[0] < 30, "{most:?}");
    eprintln!("most part files during the run {most:?}, after finish {files:?}");
    assert_eq!(read_sorted(&dir), expected(200));
    // Table folders hold exactly the listed files; staging is empty.
    for t in Table::ALL {
        let mut on_disk: Vec<String> = std::fs::read_dir(table_dir(&dir, t))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        on_disk.sort();
        let mut listed: Vec<String> = r
            .manifest()
            .parts(t)
            .iter()
            .map(|p| p.file.clone())
            .collect();
        listed.sort();
        assert_eq!(on_disk, listed, "{t}");
    }
    assert_eq!(std::fs::read_dir(staging_dir(&dir)).unwrap().count(), 0);
}

#[test]
fn compact_rewrites_into_few_globally_sorted_files() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let opts = WriterOptions {
        merge_fan_in: 1000,
        ..small_options()
    }; // no merging during the run
    let (mut w, _) = ResultsWriter::open(&dir, spec("c", SISO), OpenMode::Resume, opts).unwrap();
    for i in 0..90u128 {
        w.push(record((i * 53 + 7) % 90, SISO)).unwrap();
        if i % 3 == 2 {
            w.commit().unwrap();
        }
    }
    drop(w); // not finished: 30 small parts per table
    let m = ResultsReader::open(&dir).unwrap().manifest().clone();
    let before = [Table::Jobs, Table::Curves, Table::Signals].map(|t| m.parts(t).len());
    assert_eq!(before[0], 30);

    // A running writer keeps compaction out.
    let (w, _) =
        ResultsWriter::open(&dir, spec("c", SISO), OpenMode::Resume, small_options()).unwrap();
    assert!(matches!(
        compact(&dir, "t", &small_options()),
        Err(StoreError::LockHeld { .. })
    ));
    drop(w);

    let big = WriterOptions {
        target_part_rows: 1_000_000,
        ..small_options()
    };
    let report = compact(&dir, "0.1.0-compact", &big).unwrap();
    assert_eq!(report.files_before, before, "{report:?}");
    assert_eq!(report.files_after, [1, 1, 1]);
    assert!(report.bytes_after < report.bytes_before, "{report:?}");
    assert_eq!(read_sorted(&dir), expected(90));
    // One file per table, in (job_key, trial) order throughout.
    let r = ResultsReader::open(&dir).unwrap();
    let keys: Vec<u128> = r.jobs().map(|j| j.unwrap().job_key).collect();
    assert_eq!(keys, (0..90).collect::<Vec<_>>());
    let curve_keys: Vec<u128> = r.curves().map(|c| c.unwrap().job_key).collect();
    assert!(curve_keys.windows(2).all(|w| w[0] < w[1]));

    // With a smaller target, compaction splits at job boundaries into sorted, non-overlapping files.
    let report = compact(&dir, "t", &small_options()).unwrap();
    assert!(report.files_after[1] > 1, "{report:?}");
    let r = ResultsReader::open(&dir).unwrap();
    let mut last: Option<String> = None;
    for path in r.part_paths(Table::Curves) {
        let part_keys: Vec<String> = ilc_store_test_keys(&path);
        assert!(part_keys.windows(2).all(|w| w[0] <= w[1]));
        if let Some(l) = &last {
            assert!(part_keys[0] > *l, "files overlap");
        }
        last = part_keys.last().cloned();
    }
    assert_eq!(read_sorted(&dir), expected(90));
}

fn ilc_store_test_keys(path: &Path) -> Vec<String> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::RowAccessor;
    let file = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    file.get_row_iter(None)
        .unwrap()
        .map(|r| r.unwrap().get_string(0).unwrap().clone())
        .collect()
}

/// Jobs 0..30 in six commits of five, never merged: six parts per table.
fn six_unmerged_commits(dir: &Path) {
    let opts = WriterOptions {
        merge_fan_in: 1000,
        ..small_options()
    };
    let (mut w, _) = ResultsWriter::open(dir, spec("c", SISO), OpenMode::Resume, opts).unwrap();
    for k in 0..30u128 {
        w.push(record(k, SISO)).unwrap();
        if k % 5 == 4 {
            w.commit().unwrap();
        }
    }
}

#[test]
fn a_crash_between_a_merge_commit_and_its_clean_up_is_finished_on_open() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    six_unmerged_commits(&dir);
    // Keep the pre-merge parts, compact, then rebuild the state a crash right after the merge's manifest
    // commit leaves: old parts still in the table folders, merged parts still in staging.
    let old = tmp.path().join("old");
    std::fs::create_dir(&old).unwrap();
    let old_parts: Vec<_> = Table::ALL
        .iter()
        .flat_map(|t| ResultsReader::open(&dir).unwrap().part_paths(*t))
        .collect();
    for p in &old_parts {
        std::fs::copy(
            p,
            old.join(
                p.strip_prefix(&dir)
                    .unwrap()
                    .to_string_lossy()
                    .replace('/', "__"),
            ),
        )
        .unwrap();
    }
    compact(
        &dir,
        "t",
        &WriterOptions {
            target_part_rows: 1_000_000,
            ..small_options()
        },
    )
    .unwrap();
    let merged: Vec<_> = Table::ALL
        .iter()
        .flat_map(|t| ResultsReader::open(&dir).unwrap().part_paths(*t))
        .collect();
    for m in &merged {
        std::fs::rename(m, staging_dir(&dir).join(m.file_name().unwrap())).unwrap();
    }
    for p in &old_parts {
        std::fs::copy(
            old.join(
                p.strip_prefix(&dir)
                    .unwrap()
                    .to_string_lossy()
                    .replace('/', "__"),
            ),
            p,
        )
        .unwrap();
    }
    // Readers see each row once (they read what the manifest lists, found in staging).
    assert_eq!(read_sorted(&dir), expected(30));
    let (_w, report) =
        ResultsWriter::open(&dir, spec("c", SISO), OpenMode::Resume, small_options()).unwrap();
    assert_eq!(report.resumed_jobs, 30);
    assert_eq!(report.recovery.rolled_forward.len(), merged.len());
    let removed: BTreeSet<_> = report.recovery.removed.iter().collect();
    assert!(
        old_parts.iter().all(|p| removed.contains(p) && !p.exists()),
        "old parts removed"
    );
    assert_eq!(read_sorted(&dir), expected(30));
    assert_eq!(job_key_hex(29).len(), 32);
}

/// `compact` merges the tables together and commits them in one manifest: when one table's merge
/// fails (a curves part that is not one), nothing is committed, no merged file is left, every part
/// stays where it was, and once the part is repaired the merge goes through with every row.
#[test]
fn a_merge_failing_for_one_table_commits_none_of_them() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    six_unmerged_commits(&dir);
    let listing = || -> Vec<Vec<std::path::PathBuf>> {
        let r = ResultsReader::open(&dir).unwrap();
        Table::ALL.iter().map(|t| r.part_paths(*t)).collect()
    };
    let before = listing();
    assert!(before.iter().all(|parts| parts.len() == 6), "{before:?}");
    let broken = before[1][3].clone();
    let saved = tmp.path().join("saved.parquet");
    std::fs::copy(&broken, &saved).unwrap();
    // Garbage over its first page header, keeping the size and the footer: the folder's checks
    // pass, and only reading the rows fails, inside the curves table's merge.
    let mut bytes = std::fs::read(&broken).unwrap();
    bytes[4..68].fill(0xff);
    std::fs::write(&broken, &bytes).unwrap();
    let options = WriterOptions {
        target_part_rows: 1_000_000,
        ..small_options()
    };
    let err = compact(&dir, "t", &options).unwrap_err();
    assert!(
        matches!(err, StoreError::Arrow { .. } | StoreError::Parquet { .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains(&*broken.to_string_lossy()),
        "{err}"
    );
    assert_eq!(listing(), before);
    assert!(before.iter().flatten().all(|p| p.exists()));
    let staged: Vec<_> = std::fs::read_dir(staging_dir(&dir)).unwrap().collect();
    assert!(staged.is_empty(), "{staged:?}");
    std::fs::copy(&saved, &broken).unwrap();
    compact(&dir, "t", &options).unwrap();
    assert!(listing().iter().all(|parts| parts.len() == 1));
    assert_eq!(read_sorted(&dir), expected(30));
}
