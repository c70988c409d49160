//! Times the store's write path alone on a bench-e3-shaped load: 10,000 jobs of 50 trials in three
//! norms (500,000 `curves` rows), pushed, committed and finished like `ilc-sweep run` does (the
//! default writer options). Prints the wall time of each phase; best of `ILC_SINK_REPEAT` runs
//! (default 3).
//!
//! `cargo run --release -p ilc-store --example sink_bench [-- JOBS TRIALS]`

use std::time::Instant;

use ilc_store::{
    CurveRows, JobRecord, JobRow, NormSet, OpenMode, ResultsSpec, ResultsWriter, SignalLayout,
    WriterOptions,
};

fn record(i: u64, trials: u32) -> JobRecord {
    // Keys spread over the whole u128 range like the planner's hashes.
    let key = u128::from(i).wrapping_mul(0x9e37_79b9_7f4a_7c15_f39c_c060_5ced_c835) ^ 0x5555;
    let errors = [1.7, 1.0, 0.4]
        .map(|scale| {
            (0..trials)
                .map(|t| scale * (i as f64 + 1.0).sqrt() * 0.93f64.powi(t as i32))
                .collect()
        })
        .to_vec();
    let job = JobRow {
        job_key: key,
        study: "bench-e3".into(),
        plant: "e3".into(),
        reference: "sin5t".into(),
        law: "fast".into(),
        lp1: Some(i as f64 * 1e-3),
        ld1: Some(i as f64 * 2e-3),
        lp2: Some(0.2),
        ld2: Some(0.1),
        dt: 0.01,
        n_samples: 201,
        lead: 1,
        seed: i,
        rho_minus: Some(0.5),
        rho_bar: Some(0.9),
        trials_run: trials,
        termination: "max_trials".into(),
        final_err: vec![Some(1.0), Some(2.0), Some(3.0)],
        best_err: vec![Some(0.5), Some(1.0), Some(1.5)],
        kernel: Some("state_space".into()),
        wall_us: 100,
        ..JobRow::default()
    };
    JobRecord {
        job,
        curve: Some(CurveRows {
            job_key: key,
            trials,
            errors,
        }),
        signals: vec![],
    }
}

fn main() {
    let args: Vec<u64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let jobs = args.first().copied().unwrap_or(10_000);
    let trials = args.get(1).copied().unwrap_or(50) as u32;
    let repeat: usize = std::env::var("ILC_SINK_REPEAT")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let tmp = std::env::temp_dir().join(format!("ilc-sink-bench-{}", std::process::id()));
    let spec = ResultsSpec {
        study_text: "name = \"sink-bench\"\n".into(),
        study_hash: "00000000000000000000000000000000".into(),
        tool_version: "bench".into(),
        norms: NormSet::new(["l1", "l2", "linf"]).expect("norm names"),
        signals: SignalLayout::SISO,
    };
    let mut best = [f64::INFINITY; 3];
    for _ in 0..repeat.max(1) {
        let (mut w, _) = ResultsWriter::open(
            &tmp,
            spec.clone(),
            OpenMode::Fresh,
            WriterOptions::default(),
        )
        .expect("open");
        let recs: Vec<JobRecord> = (0..jobs).map(|i| record(i, trials)).collect();
        let t0 = Instant::now();
        for r in recs {
            w.push(r).expect("push");
        }
        let t1 = Instant::now();
        w.commit().expect("commit");
        let t2 = Instant::now();
        w.finish().expect("finish");
        let t3 = Instant::now();
        let phases = [t1 - t0, t2 - t1, t3 - t2].map(|d| d.as_secs_f64());
        let total: f64 = phases.iter().sum();
        if total < best.iter().sum() {
            best = phases;
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
    println!(
        "sink_bench {jobs} jobs x {trials} trials: push {:.1} ms, commit {:.1} ms, finish {:.1} ms, total {:.1} ms (best of {repeat})",
        best[0] * 1e3,
        best[1] * 1e3,
        best[2] * 1e3,
        best.iter().sum::<f64>() * 1e3
    );
}
