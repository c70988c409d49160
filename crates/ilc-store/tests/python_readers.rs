//! Real readers: write a small results folder, then run `$ILC_PYTHON tests/python/read_results.py DIR
//! EXPECTED.json`, which reads jobs, curves and signals with pyarrow, pandas, Polars and DuckDB and checks
//! row counts, column types, joins on `job_key`, values, and that bookkeeping files are ignored.
//!
//! `ILC_PYTHON` is set by scripts/test-all.sh (the venv from tests/python-requirements.txt). Without it the
//! test fails under CI (`CI=true`) and is skipped, loudly, elsewhere.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::{record, small_options, spec};
use ilc_store::{
    job_key_hex, JobRecord, OpenMode, ResultsReader, ResultsWriter, SignalLayout, Table,
};
use serde_json::{json, Value};

fn python() -> Option<String> {
    match std::env::var("ILC_PYTHON") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => {
            let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
            assert!(!ci, "ILC_PYTHON is not set under CI: scripts/test-all.sh must create the venv and export it");
            eprintln!(
                "\n*** SKIPPING the Python reader test: ILC_PYTHON is not set. Run scripts/test-all.sh, or\n\
                 ***   python3 -m venv .venv && .venv/bin/pip install -r tests/python-requirements.txt\n\
                 ***   ILC_PYTHON=$PWD/.venv/bin/python cargo nextest run -p ilc-store --test python_readers\n"
            );
            None
        }
    }
}

fn job_json(r: &JobRecord) -> Value {
    let j = &r.job;
    json!({
        "job_key": job_key_hex(j.job_key), "law": j.law, "plant": j.plant, "lp1": j.lp1, "lp": j.lp, "ld": j.ld,
        "dt": j.dt, "n_samples": j.n_samples, "seed": j.seed, "trials_to_tol": j.trials_to_tol,
        "theorem_holds": j.theorem_holds, "converged": j.converged, "termination": j.termination,
        "final_err_l2": j.final_err[1], "best_err_linf": j.best_err[2], "rho_bar": j.rho_bar,
        "violations": j.violations, "kernel": j.kernel, "error": j.error, "wall_us": j.wall_us,
    })
}

#[test]
fn pyarrow_pandas_polars_and_duckdb_read_the_folder() {
    let Some(python) = python() else { return };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let script = root.join("tests/python/read_results.py");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("results");
    let layout = SignalLayout::SISO;
    let recs: Vec<JobRecord> = (0..40u128).map(|i| record((i * 17) % 40, layout)).collect();

    let (mut w, _) = ResultsWriter::open(
        &dir,
        spec("py-hash", layout),
        OpenMode::Resume,
        small_options(),
    )
    .unwrap();
    for chunk in recs.chunks(6) {
        for r in chunk {
            w.push(r.clone()).unwrap();
        }
        w.commit().unwrap();
    }
    w.finish().unwrap();

    // A run in progress holds the lock; a complete, valid Parquet file in staging (as a crash or an unfinished
    // commit leaves one) must not be read by any reader.
    let (running, _) = ResultsWriter::open(
        &dir,
        spec("py-hash", layout),
        OpenMode::Resume,
        small_options(),
    )
    .unwrap();
    let reader = ResultsReader::open(&dir).unwrap();
    let mut planted = 0;
    for table in [Table::Jobs, Table::Curves] {
        let part = &reader.part_paths(table)[0];
        std::fs::copy(
            part,
            ilc_store::layout::staging_dir(&dir).join(format!("part-99999{}.parquet", planted)),
        )
        .unwrap();
        planted += 1;
    }
    assert!(dir.join("_lock").exists());

    let curve_rows: usize = recs
        .iter()
        .filter_map(|r| r.curve.as_ref())
        .map(|c| c.trials as usize)
        .sum();
    let signal_rows: usize = recs
        .iter()
        .flat_map(|r| &r.signals)
        .map(|s| s.t.len())
        .sum();
    let by_key = |k: u128| recs.iter().find(|r| r.job.job_key == k).unwrap();
    let curve = by_key(7).curve.as_ref().unwrap();
    let sig = &by_key(3).signals[0];
    let samples: Vec<Value> = [0u128, 1, 4, 7, 39]
        .iter()
        .map(|&k| job_json(by_key(k)))
        .collect();
    let expected = json!({
        "jobs": recs.len(), "curves": curve_rows, "signals": signal_rows,
        "norms": ["l1", "l2", "linf"],
        "failed": recs.iter().filter(|r| r.job.error.is_some()).count(),
        "converged": recs.iter().filter(|r| r.job.converged).count(),
        "planted_hidden": planted,
        "sample_jobs": samples,
        "sample_curves": [{
            "job_key": job_key_hex(7), "trial": 2,
            "err_l1": curve.trial(2, 3).unwrap()[0], "err_l2": curve.trial(2, 3).unwrap()[1], "err_linf": curve.trial(2, 3).unwrap()[2],
        }],
        "sample_signals": [{
            "job_key": job_key_hex(3), "trial": sig.trial, "t": sig.t, "yd": sig.yd, "y": sig.y, "u": sig.u, "e": sig.e,
        }],
    });
    let expected_path = tmp.path().join("expected.json");
    std::fs::write(
        &expected_path,
        serde_json::to_string_pretty(&expected).unwrap(),
    )
    .unwrap();

    let out = Command::new(&python)
        .arg(&script)
        .arg(&dir)
        .arg(&expected_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}{stderr}");
    assert!(
        out.status.success(),
        "read_results.py failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    assert!(stdout.contains("read_results: OK (40 jobs"), "{stdout}");
    drop(running);
}
