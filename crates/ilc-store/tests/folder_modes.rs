//! Which folders the writer accepts: new and empty folders, its own results (same study), and with
//! `Fresh` its own results of any study; never a folder that is not an ilc-sweep results folder.

mod common;

use std::path::Path;

use common::{record, small_options, spec};
use ilc_store::{
    NormSet, OpenMode, ResultsReader, ResultsSpec, ResultsWriter, SignalLayout, StoreError, Table,
};

const SISO: SignalLayout = SignalLayout::SISO;

fn write_jobs(dir: &Path, spec: ResultsSpec, keys: std::ops::Range<u128>) {
    let (mut w, _) = ResultsWriter::open(dir, spec, OpenMode::Resume, small_options()).unwrap();
    for k in keys {
        w.push(record(k, SISO)).unwrap();
    }
    w.finish().unwrap();
}

fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = walk(dir)
        .into_iter()
        .map(|p| p.strip_prefix(dir).unwrap().display().to_string())
        .collect();
    names.sort();
    names
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        }
        out.push(p);
    }
    out
}

#[test]
fn a_folder_that_is_not_a_results_folder_is_refused_and_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("thesis");
    std::fs::create_dir_all(dir.join("jobs")).unwrap();
    std::fs::write(dir.join("chapter1.tex"), b"precious").unwrap();
    std::fs::write(
        dir.join("jobs").join("part-000001.parquet"),
        b"someone else's",
    )
    .unwrap();
    let before = listing(&dir);
    for mode in [OpenMode::Fresh, OpenMode::Resume] {
        let err = ResultsWriter::open(&dir, spec("h", SISO), mode, small_options()).unwrap_err();
        assert!(
            matches!(err, StoreError::NotAResultsFolder { .. }),
            "{mode:?}: {err}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains(&dir.display().to_string()) && msg.contains("--out"),
            "{msg}"
        );
        assert_eq!(listing(&dir), before, "{mode:?} changed the folder");
    }
    assert_eq!(
        std::fs::read(dir.join("chapter1.tex")).unwrap(),
        b"precious"
    );
    // Compaction and reading refuse it as well.
    assert!(matches!(
        ilc_store::compact(&dir, "t", &small_options()),
        Err(StoreError::NoResults { .. })
    ));
    assert!(matches!(
        ResultsReader::open(&dir),
        Err(StoreError::NoResults { .. })
    ));
}

#[test]
fn an_empty_existing_folder_is_used() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, report) = ResultsWriter::open(
        tmp.path(),
        spec("h", SISO),
        OpenMode::Fresh,
        small_options(),
    )
    .unwrap();
    assert!(report.created);
    drop(w);
    assert!(listing(tmp.path()).contains(&"_manifest/manifest.json".to_string()));
}

#[test]
fn leftovers_of_an_interrupted_first_open_do_not_make_a_folder_foreign() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::create_dir_all(dir.join("_manifest")).unwrap();
    std::fs::write(dir.join("_manifest").join(".manifest.json.tmp"), b"{").unwrap();
    std::fs::create_dir_all(dir.join("jobs")).unwrap();
    let (_w, report) =
        ResultsWriter::open(dir, spec("h", SISO), OpenMode::Resume, small_options()).unwrap();
    assert!(report.created);
}

/// A fresh start's old parts are gone once the writer is, even if it never committed (its drop
/// waits for their removal, so the next writer of the folder never meets them half-removed).
#[test]
fn a_fresh_writer_dropped_without_a_commit_leaves_no_old_part() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    write_jobs(&dir, spec("old", SISO), 0..10);
    let old_parts: Vec<_> = Table::ALL
        .iter()
        .flat_map(|t| ResultsReader::open(&dir).unwrap().part_paths(*t))
        .collect();
    assert!(!old_parts.is_empty());
    let (w, _) =
        ResultsWriter::open(&dir, spec("new", SISO), OpenMode::Fresh, small_options()).unwrap();
    drop(w);
    assert!(old_parts.iter().all(|p| !p.exists()), "old parts deleted");
    let r = ResultsReader::open(&dir).unwrap();
    assert_eq!(r.manifest().study_hash, "new");
    assert!(r.committed_keys().unwrap().is_empty());
}

#[test]
fn fresh_discards_previous_results_of_any_study_but_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    write_jobs(&dir, spec("old", SISO), 0..10);
    std::fs::write(dir.join("notes.md"), b"my notes").unwrap();
    let old_parts: Vec<_> = Table::ALL
        .iter()
        .flat_map(|t| ResultsReader::open(&dir).unwrap().part_paths(*t))
        .collect();
    assert!(!old_parts.is_empty());

    let (mut w, report) =
        ResultsWriter::open(&dir, spec("new", SISO), OpenMode::Fresh, small_options()).unwrap();
    assert_eq!((report.discarded_jobs, report.resumed_jobs), (10, 0));
    for p in &old_parts {
        assert!(
            report.recovery.removed.contains(p),
            "{p:?} reported removed"
        );
    }
    // They are removed on a thread of their own while the run starts; the first commit waits
    // for that before it writes anything.
    w.push(record(3, SISO)).unwrap();
    w.commit().unwrap();
    assert!(old_parts.iter().all(|p| !p.exists()), "old parts deleted");
    assert_eq!(
        std::fs::read(dir.join("notes.md")).unwrap(),
        b"my notes",
        "files outside the tables are kept"
    );
    w.finish().unwrap();
    let r = ResultsReader::open(&dir).unwrap();
    assert_eq!(r.manifest().study_hash, "new");
    assert_eq!(
        r.committed_keys().unwrap().into_iter().collect::<Vec<_>>(),
        vec![3]
    );
}

#[test]
fn another_study_is_refused_without_fresh_and_nothing_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    write_jobs(&dir, spec("aaa", SISO), 0..4);
    let before = listing(&dir);
    let err = ResultsWriter::open(&dir, spec("bbb", SISO), OpenMode::Resume, small_options())
        .unwrap_err();
    assert!(matches!(err, StoreError::StudyMismatch { .. }), "{err}");
    let msg = err.to_string();
    for needle in ["aaa", "bbb", "--fresh", &dir.display().to_string()] {
        assert!(msg.contains(needle), "{needle:?} missing from: {msg}");
    }
    assert_eq!(listing(&dir), before);
    assert!(
        !dir.join("_lock").exists(),
        "the lock is released after a refusal"
    );

    let other_norms = ResultsSpec {
        norms: NormSet::new(["l2"]).unwrap(),
        ..spec("aaa", SISO)
    };
    let err =
        ResultsWriter::open(&dir, other_norms, OpenMode::Resume, small_options()).unwrap_err();
    assert!(matches!(err, StoreError::SpecMismatch { .. }), "{err}");
    let err = ResultsWriter::open(
        &dir,
        spec(
            "aaa",
            SignalLayout {
                outputs: 2,
                inputs: 1,
            },
        ),
        OpenMode::Resume,
        small_options(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("signal channels"), "{err}");
    assert_eq!(
        ResultsReader::open(&dir).unwrap().manifest().committed_jobs,
        4
    );
}

#[test]
fn a_path_that_is_a_file_or_under_a_file_is_refused_as_not_a_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("study.toml");
    std::fs::write(&file, b"[study]\n").unwrap();
    for dir in [file.clone(), file.join("results")] {
        for mode in [OpenMode::Fresh, OpenMode::Resume] {
            let err =
                ResultsWriter::open(&dir, spec("h", SISO), mode, small_options()).unwrap_err();
            assert!(
                matches!(&err, StoreError::NotAFolder { path } if *path == dir),
                "{}: {err}",
                dir.display()
            );
            assert!(err.to_string().contains("--out"), "{err}");
        }
        // Reading it is "no results here", not an I/O failure.
        let err = ResultsReader::open(&dir).unwrap_err();
        assert!(matches!(err, StoreError::NoResults { .. }), "{err}");
    }
    assert_eq!(std::fs::read(&file).unwrap(), b"[study]\n");
}

/// Edits the `main` manifest of `dir` as JSON.
fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("_manifest").join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn hand_edited_counts_in_a_manifest_are_reported_not_panicked_on() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good");
    write_jobs(&good, spec("h", SISO), 0..3);
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 5] = [
        (
            "committed_jobs",
            |m| m["committed_jobs"] = u64::MAX.into(),
            "committed_jobs",
        ),
        (
            "generation",
            |m| m["generation"] = u64::MAX.into(),
            "generation",
        ),
        (
            "next_part",
            |m| m["next_part"] = u64::MAX.into(),
            "next_part",
        ),
        (
            "outputs",
            |m| m["signals"]["outputs"] = 1_000_000_000u64.into(),
            "signals.outputs",
        ),
        (
            "inputs",
            |m| m["signals"]["inputs"] = 0.into(),
            "signals.inputs",
        ),
    ];
    for (name, edit, needle) in cases {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for e in walk(&good) {
            let to = dir.join(e.strip_prefix(&good).unwrap());
            if e.is_dir() {
                std::fs::create_dir_all(&to).unwrap();
            } else {
                std::fs::create_dir_all(to.parent().unwrap()).unwrap();
                std::fs::copy(&e, &to).unwrap();
            }
        }
        edit_manifest(&dir, edit);
        let before = listing(&dir);
        let err = ResultsReader::open(&dir).unwrap_err();
        assert!(
            matches!(&err, StoreError::CorruptManifest { reason, .. } if reason.contains(needle)),
            "{name}: {err}"
        );
        let err = ResultsWriter::open(&dir, spec("h", SISO), OpenMode::Resume, small_options())
            .unwrap_err();
        assert!(
            matches!(&err, StoreError::CorruptManifest { reason, .. } if reason.contains(needle)),
            "{name}: {err}"
        );
        assert_eq!(listing(&dir), before, "{name}: the folder changed");
    }
}
