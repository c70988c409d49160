//! Schema round trip: records written through the writer come back identical through the reader, for SISO
//! and MIMO layouts, nulls included; and the files are what the issue specifies (zstd, dictionary strings,
//! bounded row groups, study metadata, sorted rows).

mod common;

use std::collections::BTreeMap;
use std::fs::File;

use common::{record, small_options, spec};
use ilc_store::part::{
    read_part_metadata, META_SCHEMA_VERSION, META_STUDY_HASH, META_STUDY_TEXT, META_TABLE,
    META_TOOL_VERSION,
};
use ilc_store::{
    job_key_hex, CurveRows, JobRecord, JobRow, NormSet, OpenMode, ResultsReader, ResultsSpec,
    ResultsWriter, SignalLayout, SignalRows, Table, SCHEMA_VERSION,
};
use parquet::basic::{Compression, Encoding};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::RowAccessor;
use proptest::prelude::*;

fn write_all(dir: &std::path::Path, spec: ResultsSpec, recs: &[JobRecord], per_commit: usize) {
    let (mut w, _) = ResultsWriter::open(dir, spec, OpenMode::Resume, small_options()).unwrap();
    for chunk in recs.chunks(per_commit) {
        for r in chunk {
            w.push(r.clone()).unwrap();
        }
        w.commit().unwrap();
    }
    w.finish().unwrap();
}

type Tables = (Vec<JobRow>, Vec<CurveRows>, Vec<SignalRows>);

fn read_sorted(dir: &std::path::Path) -> Tables {
    let r = ResultsReader::open(dir).unwrap();
    let mut jobs: Vec<JobRow> = r.jobs().collect::<Result<_, _>>().unwrap();
    let mut curves: Vec<CurveRows> = r.curves().collect::<Result<_, _>>().unwrap();
    let mut signals: Vec<SignalRows> = r.signals().collect::<Result<_, _>>().unwrap();
    jobs.sort_by_key(|j| j.job_key);
    curves.sort_by_key(|c| c.job_key);
    signals.sort_by_key(|s| (s.job_key, s.trial));
    (jobs, curves, signals)
}

fn expected(recs: &[JobRecord]) -> Tables {
    let mut recs = recs.to_vec();
    recs.sort_by_key(|r| r.job.job_key);
    let jobs = recs.iter().map(|r| r.job.clone()).collect();
    let curves = recs.iter().filter_map(|r| r.curve.clone()).collect();
    let signals = recs.iter().flat_map(|r| r.signals.clone()).collect();
    (jobs, curves, signals)
}

/// A scrambled key order, so sorting inside parts is exercised.
fn scrambled(n: u128) -> Vec<u128> {
    (0..n).map(|i| (i * 37 + 11) % n).collect()
}

#[test]
fn siso_and_mimo_round_trip_exactly() {
    for layout in [
        SignalLayout::SISO,
        SignalLayout {
            outputs: 2,
            inputs: 3,
        },
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let recs: Vec<JobRecord> = scrambled(53)
            .into_iter()
            .map(|k| record(k, layout))
            .collect();
        write_all(&dir, spec("h1", layout), &recs, 9);
        let got = read_sorted(&dir);
        let want = expected(&recs);
        assert_eq!(got.0.len(), 53);
        assert_eq!(
            got.1.len(),
            53 - 10,
            "failed jobs (every 5th) have no curve"
        );
        assert!(
            got.2.len() > 20,
            "signals of every 3rd job: {}",
            got.2.len()
        );
        assert_eq!(got, want, "layout {layout:?}");
    }
}

#[test]
fn files_are_zstd_but_the_curves_norms_dictionary_encoded_bounded_sorted_and_carry_the_study() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let s = spec("hash-xyz", SignalLayout::SISO);
    let recs: Vec<JobRecord> = scrambled(30)
        .into_iter()
        .map(|k| record(k, SignalLayout::SISO))
        .collect();
    write_all(&dir, s.clone(), &recs, 30);
    let reader = ResultsReader::open(&dir).unwrap();
    for table in Table::ALL {
        let paths = reader.part_paths(table);
        assert!(!paths.is_empty(), "{table} has parts");
        for path in paths {
            let kv: BTreeMap<String, Option<String>> =
                read_part_metadata(&path).unwrap().into_iter().collect();
            assert_eq!(kv[META_STUDY_TEXT].as_deref(), Some(s.study_text.as_str()));
            assert_eq!(kv[META_STUDY_HASH].as_deref(), Some("hash-xyz"));
            assert_eq!(kv[META_TOOL_VERSION].as_deref(), Some("0.1.0-test"));
            assert_eq!(
                kv[META_SCHEMA_VERSION].as_deref(),
                Some(SCHEMA_VERSION.to_string().as_str())
            );
            assert_eq!(kv[META_TABLE].as_deref(), Some(table.name()));

            let file = SerializedFileReader::new(File::open(&path).unwrap()).unwrap();
            let meta = file.metadata();
            assert!(
                meta.num_row_groups() > 1 || meta.file_metadata().num_rows() <= 7,
                "{}",
                path.display()
            );
            let mut prev: Option<(String, i64)> = None;
            for g in 0..meta.num_row_groups() {
                let rg = meta.row_group(g);
                assert!(
                    rg.num_rows() <= 7,
                    "row group of {} rows in {}",
                    rg.num_rows(),
                    path.display()
                );
                for col in rg.columns() {
                    let name = col.column_path().string();
                    // The curves' error norms are stored uncompressed (incompressible mantissas,
                    // see part.rs); every other column is zstd.
                    let raw = table == Table::Curves && name.starts_with("err_");
                    if raw {
                        assert_eq!(col.compression(), Compression::UNCOMPRESSED, "{name}");
                    } else {
                        assert!(
                            matches!(col.compression(), Compression::ZSTD(_)),
                            "{name} not zstd"
                        );
                    }
                    if [
                        "study",
                        "plant",
                        "reference",
                        "law",
                        "termination",
                        "kernel",
                    ]
                    .contains(&name.as_str())
                    {
                        let encodings: Vec<Encoding> = col.encodings().collect();
                        assert!(
                            encodings.contains(&Encoding::RLE_DICTIONARY)
                                || encodings.contains(&Encoding::PLAIN_DICTIONARY),
                            "{name} encodings {encodings:?}"
                        );
                    }
                }
            }
            // Rows are sorted by (job_key, trial) in every file.
            let rows = file.get_row_iter(None).unwrap();
            for row in rows {
                let row = row.unwrap();
                let key = row.get_string(0).unwrap().clone();
                let trial = if table == Table::Jobs {
                    0
                } else {
                    row.get_long(1).unwrap()
                };
                if let Some(p) = &prev {
                    // Strictly increasing (job_key, trial) for jobs and curves; signals repeat it per sample.
                    let ok = if table == Table::Signals {
                        (key.clone(), trial) >= *p
                    } else {
                        (key.clone(), trial) > *p
                    };
                    assert!(
                        ok,
                        "{} not sorted: {p:?} then {key} {trial}",
                        path.display()
                    );
                }
                prev = Some((key, trial));
            }
        }
    }
    assert_eq!(read_sorted(&dir), expected(&recs));
}

#[test]
fn key_column_is_hex_and_sorts_like_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let keys = [u128::MAX, 0, 1 << 100, 255];
    let recs: Vec<JobRecord> = keys
        .iter()
        .map(|&k| record(k, SignalLayout::SISO))
        .collect();
    write_all(&dir, spec("h", SignalLayout::SISO), &recs, 10);
    let r = ResultsReader::open(&dir).unwrap();
    let path = &r.part_paths(Table::Jobs)[0];
    let file = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
    let texts: Vec<String> = file
        .get_row_iter(None)
        .unwrap()
        .map(|row| row.unwrap().get_string(0).unwrap().clone())
        .collect();
    let mut sorted = keys.to_vec();
    sorted.sort();
    assert_eq!(
        texts,
        sorted.iter().map(|&k| job_key_hex(k)).collect::<Vec<_>>()
    );
}

#[test]
fn rows_not_matching_the_layout_are_refused_with_the_job_named() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut w, _) = ResultsWriter::open(
        tmp.path().join("o"),
        spec("h", SignalLayout::SISO),
        OpenMode::Resume,
        small_options(),
    )
    .unwrap();
    let mut bad = record(3, SignalLayout::SISO);
    bad.job.final_err.pop();
    let err = w.push(bad).unwrap_err().to_string();
    assert!(
        err.contains(&job_key_hex(3)) && err.contains("3 norms"),
        "{err}"
    );
    let mut bad = record(6, SignalLayout::SISO);
    bad.signals[0].u.push(1.0);
    let err = w.push(bad).unwrap_err().to_string();
    assert!(err.contains("signal u"), "{err}");
    w.push(record(7, SignalLayout::SISO)).unwrap();
    let err = w
        .push(record(7, SignalLayout::SISO))
        .unwrap_err()
        .to_string();
    assert!(err.contains("already written"), "{err}");
    w.commit().unwrap();
    let err = w
        .push(record(7, SignalLayout::SISO))
        .unwrap_err()
        .to_string();
    assert!(err.contains("already written"), "{err}");
    assert_eq!(w.committed_keys().len(), 1);
}

fn opt_f64() -> impl Strategy<Value = Option<f64>> {
    prop_oneof![
        Just(None),
        (-1e300f64..1e300).prop_map(Some),
        Just(Some(f64::INFINITY)),
        Just(Some(-0.0))
    ]
}

fn text() -> impl Strategy<Value = String> {
    prop_oneof![
        Just(String::new()),
        "[a-zA-Z0-9 _.-]{1,12}",
        Just("ü–λ∞".to_string())
    ]
}

prop_compose! {
    fn job_row(n_norms: usize)(
        job_key in any::<u128>(), study in text(), plant in text(), reference in text(), law in text(),
        gains in proptest::collection::vec(opt_f64(), 6), bounds in proptest::collection::vec(opt_f64(), 9),
        dt in 0.0f64..1.0, ints in proptest::collection::vec(any::<u32>(), 4), seed in any::<u64>(),
        theorem_holds in proptest::option::of(any::<bool>()), flags in (any::<bool>(), any::<bool>()),
        trials_to_tol in proptest::option::of(any::<u32>()), termination in "[a-z_]{1,10}",
        errs in proptest::collection::vec(opt_f64(), 2 * n_norms),
        viol in (proptest::option::of(any::<u32>()), proptest::option::of(any::<u32>())),
        kernel in proptest::option::of(text()), wall_us in 0u64..(i64::MAX as u64), error in proptest::option::of(text()),
    ) -> JobRow {
        JobRow {
            job_key, study, plant, reference, law,
            lp1: gains[0], ld1: gains[1], lp2: gains[2], ld2: gains[3], lp: gains[4], ld: gains[5],
            dt, n_samples: ints[0], lead: ints[1], replicate: ints[2], seed,
            rho_minus: bounds[0], rho_1: bounds[1], rho_2: bounds[2], rho_bar: bounds[3], rho_bar_paper: bounds[4],
            rho_p_type: bounds[5], spectral_radius: bounds[6], theorem_holds,
            trials_run: ints[3], converged: flags.0, trials_to_tol, diverged: flags.1, termination,
            final_err: errs[..n_norms].to_vec(), best_err: errs[n_norms..].to_vec(), max_ratio: bounds[7],
            violations: viol.0, violations_paper: viol.1, kernel, wall_us, error,
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Every representable jobs row (any values, any nulls, any text) survives the trip through Parquet.
    #[test]
    fn any_jobs_rows_round_trip(rows in proptest::collection::vec(job_row(2), 1..20)) {
        let mut rows = rows;
        rows.sort_by_key(|r| r.job_key);
        rows.dedup_by_key(|r| r.job_key);
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let spec = ResultsSpec { norms: NormSet::new(["l2", "lambda_0_9"]).unwrap(), ..spec("p", SignalLayout::SISO) };
        let recs: Vec<JobRecord> = rows.iter().map(|j| JobRecord { job: j.clone(), curve: None, signals: vec![] }).collect();
        write_all(&dir, spec, &recs, 7);
        let got = read_sorted(&dir).0;
        prop_assert_eq!(got, rows);
    }
}
