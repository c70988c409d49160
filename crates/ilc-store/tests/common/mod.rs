//! Shared fixtures for the ilc-store integration tests: a study spec and records whose every value is a
//! deterministic function of the job key, so any mix-up between jobs, columns or trials shows.
#![allow(dead_code)]

use ilc_store::{
    CurveRows, JobRecord, JobRow, NormSet, ResultsSpec, SignalLayout, SignalRows, WriterOptions,
};

/// A spec recording three norms, SISO or MIMO signals.
pub fn spec(hash: &str, signals: SignalLayout) -> ResultsSpec {
    ResultsSpec {
        study_text: format!("# canonical study text\nname = \"fixture\"\nhash = \"{hash}\"\n"),
        study_hash: hash.to_string(),
        tool_version: "0.1.0-test".to_string(),
        norms: NormSet::new(["l1", "l2", "linf"]).unwrap(),
        signals,
    }
}

/// Small row groups, batches and merge thresholds so tests exercise multi-group files and merging.
pub fn small_options() -> WriterOptions {
    let mut o = WriterOptions::default();
    o.format.row_group_rows = 7;
    o.batch_rows = 5;
    o.auto_commit_rows = 1_000_000;
    o.target_part_rows = 40;
    o.merge_fan_in = 4;
    o
}

/// Number of trials of job `key` (1..=6).
pub fn trials_of(key: u128) -> u32 {
    (key % 6) as u32 + 1
}

/// Error of job `key`, trial `k`, norm `j`.
pub fn err_value(key: u128, k: u32, j: usize) -> f64 {
    (key as f64 + 1.0) / f64::from(k) + j as f64 * 0.25
}

/// The record of job `key`: every column varies with the key; some columns are null for some keys;
/// every 5th job is a failed job; every 3rd records signals of its first and last trial.
pub fn record(key: u128, signals: SignalLayout) -> JobRecord {
    let trials = trials_of(key);
    let failed = key % 5 == 4;
    let mut curve = CurveRows::new(key);
    for k in 1..=trials {
        let errs: Vec<f64> = (0..3).map(|j| err_value(key, k, j)).collect();
        curve.push_trial(&errs);
    }
    let kf = key as f64;
    let job = JobRow {
        job_key: key,
        study: "fixture".into(),
        plant: format!("plant{}", key % 3),
        reference: format!("ref{}", key % 2),
        law: if key % 2 == 0 {
            "fast".into()
        } else {
            "pd-type".into()
        },
        lp1: (key % 2 == 0).then_some(0.1 * kf),
        ld1: (key % 2 == 0).then_some(0.2 * kf),
        lp2: (key % 2 == 0).then_some(0.3 * kf),
        ld2: (key % 2 == 0).then_some(0.4 * kf),
        lp: (key % 2 == 1).then_some(0.5 * kf),
        ld: (key % 2 == 1).then_some(0.6 * kf),
        dt: 1e-3 * (1.0 + kf),
        n_samples: (key as u32).wrapping_add(10),
        lead: (key % 3) as u32,
        replicate: (key % 4) as u32,
        seed: u64::MAX - key as u64,
        rho_minus: (!failed).then_some(0.9 + kf),
        rho_1: (!failed).then_some(0.11 + kf),
        rho_2: (!failed).then_some(0.12 + kf),
        rho_bar: (!failed).then_some(0.13 + kf),
        rho_bar_paper: (!failed).then_some(0.14 + kf),
        rho_p_type: (!failed && key % 2 == 0).then_some(0.15 + kf),
        spectral_radius: (!failed).then_some(0.16 + kf),
        theorem_holds: if failed { None } else { Some(key % 3 == 0) },
        trials_run: if failed { 0 } else { trials },
        converged: !failed && key % 4 == 0,
        trials_to_tol: (!failed && key % 4 == 0).then_some(trials),
        diverged: !failed && key % 4 == 1,
        termination: if failed {
            "ill_posed".into()
        } else if key % 4 == 0 {
            "converged".into()
        } else if key % 4 == 1 {
            "diverged".into()
        } else {
            "max_trials".into()
        },
        final_err: (0..3)
            .map(|j| (!failed).then(|| err_value(key, trials, j)))
            .collect(),
        best_err: (0..3)
            .map(|j| (!failed).then(|| err_value(key, trials, j) * 0.5))
            .collect(),
        max_ratio: (!failed).then_some(1.0 + 1e-3 * kf),
        violations: (!failed).then_some((key % 3) as u32),
        violations_paper: (!failed).then_some((key % 2) as u32),
        kernel: (!failed).then(|| "dense".to_string()),
        wall_us: 1000 + (key % 1_000_000) as u64,
        error: failed.then(|| format!("plant{} is ill-posed: rho_minus <= 0", key % 3)),
    };
    let signals = if key % 3 == 0 && !failed {
        [1, trials]
            .iter()
            .copied()
            .collect::<std::collections::BTreeSet<u32>>()
            .into_iter()
            .map(|k| signal(key, k, signals))
            .collect()
    } else {
        Vec::new()
    };
    JobRecord {
        job,
        curve: (!failed).then_some(curve),
        signals,
    }
}

/// Recorded signals of job `key`, trial `k`: 4 samples.
pub fn signal(key: u128, k: u32, layout: SignalLayout) -> SignalRows {
    let n = 4;
    let v = |base: f64, i: usize, c: usize| {
        base + key as f64 * 10.0 + f64::from(k) + i as f64 * 0.01 + c as f64 * 0.001
    };
    let chan = |base: f64, channels: usize| {
        (0..n)
            .flat_map(|i| (0..channels).map(move |c| v(base, i, c)))
            .collect()
    };
    SignalRows {
        job_key: key,
        trial: k,
        t: (0..n).map(|i| i as f64 * 0.5).collect(),
        yd: chan(1000.0, layout.outputs),
        y: chan(2000.0, layout.outputs),
        u: chan(3000.0, layout.inputs),
        e: chan(4000.0, layout.outputs),
    }
}
