//! Write a synthetic results folder at realistic scale and report time, file sizes and peak memory:
//! `cargo run --release -p ilc-store --example synthetic_results -- DIR [JOBS] [TRIALS]`.
//! Values are synthetic (no simulation here); the point is the storage path's cost.

use std::time::Instant;

use ilc_store::{
    CurveRows, JobRecord, JobRow, NormSet, OpenMode, ResultsReader, ResultsSpec, ResultsWriter,
    SignalLayout, Table, WriterOptions,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1) else {
        eprintln!("usage: synthetic_results DIR [JOBS=200000] [TRIALS=20]");
        std::process::exit(2);
    };
    let jobs: u128 = args.get(2).map_or(Ok(200_000), |s| s.parse())?;
    let trials: u32 = args.get(3).map_or(Ok(20), |s| s.parse())?;
    let spec = ResultsSpec {
        study_text: "name = \"synthetic\"\n".into(),
        study_hash: "synthetic".into(),
        tool_version: env!("CARGO_PKG_VERSION").into(),
        norms: NormSet::new(["l1", "l2", "linf"])?,
        signals: SignalLayout::SISO,
    };
    let start = Instant::now();
    let (mut w, _) = ResultsWriter::open(dir, spec, OpenMode::Fresh, WriterOptions::default())?;
    let mut commits = 0;
    for i in 0..jobs {
        // Spread keys like a hash would.
        let key = i.wrapping_mul(0x9E37_79B9_7F4A_7C15_F39C_C060_5CED_C835) ^ 0x5555;
        let mut curve = CurveRows::new(key);
        let mut e = 1.0 + (i % 97) as f64;
        for _ in 0..trials {
            curve.push_trial(&[e * 1.3, e, e * 0.7]);
            e *= 0.61 + (i % 13) as f64 * 0.01;
        }
        let job = JobRow {
            job_key: key,
            study: "synthetic".into(),
            plant: format!("plant{}", i % 4),
            reference: "step".into(),
            law: "fast".into(),
            lp1: Some((i % 100) as f64 * 0.01),
            ld1: Some((i / 100 % 100) as f64 * 0.01),
            lp2: Some(0.1),
            ld2: Some(0.0),
            dt: 1e-3,
            n_samples: 200,
            seed: i as u64,
            rho_minus: Some(0.9),
            rho_1: Some(0.2),
            rho_2: Some(0.1),
            rho_bar: Some(0.33),
            rho_bar_paper: Some(0.35),
            spectral_radius: Some(0.61),
            theorem_holds: Some(i % 3 == 0),
            trials_run: trials,
            converged: i % 2 == 0,
            trials_to_tol: (i % 2 == 0).then_some(trials / 2),
            termination: if i % 2 == 0 {
                "converged".into()
            } else {
                "max_trials".into()
            },
            final_err: vec![Some(e * 1.3), Some(e), Some(e * 0.7)],
            best_err: vec![Some(e * 1.3), Some(e), Some(e * 0.7)],
            max_ratio: Some(0.7),
            violations: Some(0),
            violations_paper: Some(0),
            kernel: Some("dense".into()),
            wall_us: 150 + (i % 50) as u64,
            ..JobRow::default()
        };
        w.push(JobRecord {
            job,
            curve: Some(curve),
            signals: vec![],
        })?;
        if i % 20_000 == 19_999 {
            w.commit()?;
            commits += 1;
        }
    }
    let manifest = w.finish()?;
    let elapsed = start.elapsed();
    let r = ResultsReader::open(dir)?;
    for t in Table::ALL {
        let parts = manifest.parts(t);
        let bytes: u64 = parts.iter().map(|p| p.bytes).sum();
        println!(
            "{t}: {} rows in {} files, {:.1} MB ({:.1} bytes/row)",
            manifest.rows(t),
            parts.len(),
            bytes as f64 / 1e6,
            bytes as f64 / manifest.rows(t).max(1) as f64
        );
    }
    let t0 = Instant::now();
    let keys = r.committed_keys()?;
    println!(
        "{jobs} jobs, {commits} explicit commits, written in {:.2} s ({:.0} jobs/s); committed keys read back in {:.3} s ({})",
        elapsed.as_secs_f64(),
        jobs as f64 / elapsed.as_secs_f64(),
        t0.elapsed().as_secs_f64(),
        keys.len()
    );
    if let Ok(status) = std::fs::read_to_string("/proc/self/status") {
        if let Some(line) = status.lines().find(|l| l.starts_with("VmHWM")) {
            println!(
                "peak resident memory: {}",
                line.trim_start_matches("VmHWM:").trim()
            );
        }
    }
    Ok(())
}
