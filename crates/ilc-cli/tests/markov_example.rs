//! studies/examples/measured-e3.toml through the `ilc-sweep` binary: E3 as a continuous
//! state-space model and as a `kind = "markov"` plant read from e3-impulse.csv (its ZOH Markov
//! parameters from the closed form (1 - a) a^(j-1), a = e^(-2 dt), not from the engine's
//! discretiser). Every job on the measured plant matches its twin on the model: error curves
//! and bounds to 1e-9, each on its own kernel (state-space lanes for the model, the dense
//! lifted operator for the measured plant).

use std::collections::HashMap;
use std::path::PathBuf;

use assert_cmd::Command;
use ilc_store::{JobRow, ResultsReader};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

#[test]
fn measured_e3_matches_the_model_it_came_from() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("measured-e3");
    let r = Command::cargo_bin("ilc-sweep")
        .unwrap()
        .env_remove("SLURM_ARRAY_TASK_ID")
        .args(["run", "--progress", "none", "--out"])
        .arg(&out)
        .arg(repo().join("studies/examples/measured-e3.toml"))
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "run failed ({:?}): {}",
        r.status.code(),
        String::from_utf8_lossy(&r.stderr)
    );
    let reader = ResultsReader::open(&out).expect("results folder");
    let jobs: Vec<JobRow> = reader.jobs().map(|r| r.expect("jobs row")).collect();
    let n_norms = reader.schemas().norms.names().len();
    let curves: HashMap<_, _> = reader
        .curves()
        .map(|c| c.expect("curve rows"))
        .map(|c| (c.job_key, c))
        .collect();
    assert_eq!(jobs.len(), 48);
    assert!(jobs.iter().all(|j| j.error.is_none() && j.trials_run == 30));
    let gains = |j: &JobRow| {
        (
            j.lp1.map(f64::to_bits),
            j.ld1.map(f64::to_bits),
            j.lp2.map(f64::to_bits),
        )
    };
    let model: HashMap<_, &JobRow> = jobs
        .iter()
        .filter(|j| j.plant == "e3-model")
        .map(|j| (gains(j), j))
        .collect();
    assert_eq!(model.len(), 24);
    let (mut worst_curve, mut worst_bound) = (0.0_f64, 0.0_f64);
    let (mut compared, mut fallen) = (0, 0);
    for mj in jobs.iter().filter(|j| j.plant == "e3-measured") {
        let sj = model[&gains(mj)];
        assert_eq!(sj.kernel.as_deref(), Some("state-space"));
        assert_eq!(mj.kernel.as_deref(), Some("dense-lifted"));
        assert_eq!(
            (mj.lead, mj.n_samples, mj.dt),
            (sj.lead, sj.n_samples, sj.dt)
        );
        assert_eq!(mj.theorem_holds, sj.theorem_holds);
        for (a, b) in [
            (mj.rho_bar, sj.rho_bar),
            (mj.rho_minus, sj.rho_minus),
            (mj.spectral_radius, sj.spectral_radius),
        ] {
            worst_bound = worst_bound.max(rel(a.unwrap(), b.unwrap()));
        }
        let (cm, cs) = (&curves[&mj.job_key], &curves[&sj.job_key]);
        for k in 0..n_norms {
            let a: Vec<f64> = (1..=30).map(|t| cm.trial(t, n_norms).unwrap()[k]).collect();
            let b: Vec<f64> = (1..=30).map(|t| cs.trial(t, n_norms).unwrap()[k]).collect();
            let scale = b.iter().fold(0.0_f64, |s, x| s.max(x.abs()));
            for (x, y) in a.iter().zip(&b) {
                worst_curve = worst_curve.max((x - y).abs() / scale);
            }
            if b[29] < 1e-3 * b[0] {
                fallen += 1;
            }
        }
        compared += 1;
    }
    assert_eq!(compared, 24);
    // In most jobs the error falls by three orders of magnitude over the 30 trials, so the
    // match is not carried by the first trials alone.
    eprintln!(
        "{fallen} of {} curves fall below 1e-3 of trial 1",
        24 * n_norms
    );
    assert!(fallen * 2 > 24 * n_norms, "{fallen}");
    assert!(worst_curve <= 1e-9, "curves differ by {worst_curve:e}");
    assert!(worst_bound <= 1e-9, "bounds differ by {worst_bound:e}");
    eprintln!("measured vs model: curves {worst_curve:e}, bounds {worst_bound:e}");
}
