//! Glue between the engine's results and the store's plain records: one function per table
//! row kind, so the mapping of outcome fields to columns is written once.

use ilc_engine::JobResult;
use ilc_store::{
    lambda_norm_name, lp_norm_name, CurveRows, JobRecord, JobRow, SignalLayout, SignalRows,
};
use ilc_study::{Job, PNorm, Record, RunSettings, Study};

/// The store's norm names of a study's recorded norms, in the engine's column order (the p
/// norms, then the lambda norms).
pub fn norm_names(run: &RunSettings) -> Vec<String> {
    run.norms
        .iter()
        .map(|p| match p {
            PNorm::P(p) => lp_norm_name(*p),
            PNorm::Inf => lp_norm_name(f64::INFINITY),
        })
        .chain(run.lambdas.iter().map(|&l| lambda_norm_name(l)))
        .collect()
}

/// The widest plant of the study fixes the signal table's channel columns (narrower plants
/// leave the extra channels NaN).
pub fn signal_layout(study: &Study) -> SignalLayout {
    let mut layout = SignalLayout {
        outputs: 1,
        inputs: 1,
    };
    for p in &study.plants {
        layout.outputs = layout.outputs.max(p.base.outputs());
        layout.inputs = layout.inputs.max(p.base.inputs());
    }
    layout
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// The plant column: its name and, for a family point, the parameter values.
fn plant_label(job: &Job) -> String {
    let p = &job.plant;
    if p.params.is_empty() {
        p.name.to_string()
    } else {
        let params: Vec<String> = p.params.iter().map(|(k, v)| format!("{k}={v}")).collect();
        format!("{}[{}]", p.name, params.join(","))
    }
}

/// Everything one finished job writes (its error curves are moved, not copied).
pub fn job_record(study: &Study, layout: SignalLayout, n_norms: usize, r: JobResult) -> JobRecord {
    let JobResult {
        job: j,
        outcome: mut o,
        error,
        wall_us,
    } = r;
    let ran = o.trials_run > 0;
    let b = &o.bounds;
    let opt = |v: f64| if ran { finite(v) } else { None };
    // rho_bar is +inf when rho_minus <= 0: keep that (it is a statement, not a missing value).
    let rho = |v: f64| if ran && !v.is_nan() { Some(v) } else { None };
    let norms = |v: &[f64]| -> Vec<Option<f64>> {
        (0..n_norms)
            .map(|i| v.get(i).copied().filter(|x| !x.is_nan()))
            .collect()
    };
    let job = JobRow {
        job_key: j.key.0,
        study: study.name.clone(),
        plant: plant_label(&j),
        reference: j.reference.name.clone(),
        law: j.law.name().to_string(),
        lp1: j.gains.lp1,
        ld1: j.gains.ld1,
        lp2: j.gains.lp2,
        ld2: j.gains.ld2,
        lp: j.gains.lp,
        ld: j.gains.ld,
        dt: j.sampling.dt,
        n_samples: j.sampling.n_samples as u32,
        lead: o.lead as u32,
        replicate: j.replicate,
        seed: j.seed,
        rho_minus: rho(b.rho_minus),
        rho_1: rho(b.rho_1),
        rho_2: rho(b.rho_2),
        rho_bar: rho(b.rho_bar),
        rho_bar_paper: rho(b.rho_bar_paper),
        rho_p_type: rho(b.rho_p_type),
        spectral_radius: opt(o.spectral_radius),
        theorem_holds: ran.then_some(b.theorem_holds),
        trials_run: o.trials_run as u32,
        converged: o.converged,
        trials_to_tol: o.trials_to_tol.map(|t| t as u32),
        diverged: o.diverged,
        termination: o.termination.code().to_string(),
        final_err: norms(&o.final_norms),
        best_err: norms(&o.best_norms),
        max_ratio: opt(o.max_ratio),
        violations: ran.then_some(o.violations as u32),
        violations_paper: ran.then_some(o.violations_paper as u32),
        kernel: Some(o.kernel.to_string()),
        wall_us,
        error,
    };
    let curve = (study.output.record != Record::Summary).then(|| {
        // The runner's curves, one vector per norm, become the record's as they are. Were they
        // ragged (the runner records every norm every trial), a missing value reads NaN.
        let trials = o.curves.first().map_or(0, Vec::len);
        let mut errors = std::mem::take(&mut o.curves);
        errors.resize_with(n_norms, Vec::new);
        for norm in &mut errors {
            norm.resize(trials, f64::NAN);
        }
        CurveRows {
            job_key: j.key.0,
            trials: trials as u32,
            errors,
        }
    });
    let dt = j.sampling.dt;
    // Only trials that ran: the outcome holds a (zero) slot for every requested trial up to
    // max_trials, also for jobs that stopped earlier.
    let signals = o
        .signals
        .iter()
        .filter(|s| s.trial >= 1 && s.trial <= o.trials_run)
        .map(|s| {
            let n = s.y.nrows();
            let widen = |m: &faer::Mat<f64>, width: usize, f: &dyn Fn(usize, usize) -> f64| {
                let mut v = Vec::with_capacity(n * width);
                for i in 0..n {
                    for c in 0..width {
                        v.push(if c < m.ncols() { f(i, c) } else { f64::NAN });
                    }
                }
                v
            };
            SignalRows {
                job_key: j.key.0,
                trial: s.trial as u32,
                t: (0..n).map(|i| i as f64 * dt).collect(),
                yd: widen(&s.y, layout.outputs, &|i, c| s.y[(i, c)] + s.e[(i, c)]),
                y: widen(&s.y, layout.outputs, &|i, c| s.y[(i, c)]),
                u: widen(&s.u, layout.inputs, &|i, c| s.u[(i, c)]),
                e: widen(&s.e, layout.outputs, &|i, c| s.e[(i, c)]),
            }
        })
        .collect();
    JobRecord {
        job,
        curve,
        signals,
    }
}
