//! Plain Rust records the engine fills and the writer consumes: one [`JobRecord`] per finished job, holding
//! its `jobs` row, its error curve and any recorded signals. Reading a results folder gives the same types
//! back, so a round trip is an equality check.

use crate::error::{Result, StoreError};
use crate::key::{job_key_hex, JobKey};
use crate::schema::{SignalLayout, TableSchemas};

/// One row of the `jobs` table. Field names are the column names; `final_err` and `best_err` hold one value
/// per recorded norm, in [`crate::NormSet`] order (columns `final_err_<norm>`, `best_err_<norm>`).
/// A job that failed (ill-posed, non-finite) is still a row: its `termination` and `error` say what happened
/// and the values it never computed are `None` (null).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JobRow {
    /// The planner's key of the job.
    pub job_key: JobKey,
    /// Study name.
    pub study: String,
    /// Plant name.
    pub plant: String,
    /// Reference trajectory name.
    pub reference: String,
    /// Learning-law name.
    pub law: String,
    /// Fast-law gain Lp1 on e_k (`None` when the law lacks it). Laws: u_{k+1} = u_k + Lp1 e_k
    /// + Ld1 (e_{k-1} - e_k) + Lp2 e_{k+1} + Ld2 (e_k - e_{k+1}); scalar gains (SISO, or a multiple of I).
    pub lp1: Option<f64>,
    /// Fast-law gain Ld1 on (e_{k-1} - e_k).
    pub ld1: Option<f64>,
    /// Fast-law gain Lp2 on the current trial's error e_{k+1}.
    pub lp2: Option<f64>,
    /// Fast-law gain Ld2 on (e_k - e_{k+1}).
    pub ld2: Option<f64>,
    /// P gain of a pd-type law.
    pub lp: Option<f64>,
    /// D gain of a pd-type law.
    pub ld: Option<f64>,
    /// Sample time in seconds.
    pub dt: f64,
    /// Samples per trial.
    pub n_samples: u32,
    /// Lead (relative-degree shift) in samples.
    pub lead: u32,
    /// Replicate index of this grid point.
    pub replicate: u32,
    /// Seed of the job's random streams.
    pub seed: u64,
    /// Bound rho_- of the theorem.
    pub rho_minus: Option<f64>,
    /// Bound rho_1.
    pub rho_1: Option<f64>,
    /// Bound rho_2.
    pub rho_2: Option<f64>,
    /// Contraction bound rho_bar as re-derived.
    pub rho_bar: Option<f64>,
    /// rho_bar as printed in the paper.
    pub rho_bar_paper: Option<f64>,
    /// Classical P-type bound.
    pub rho_p_type: Option<f64>,
    /// Spectral radius of the lifted trial-to-trial map.
    pub spectral_radius: Option<f64>,
    /// Whether the theorem's sufficient condition holds (`None` when it could not be evaluated).
    pub theorem_holds: Option<bool>,
    /// Trials actually run (0 for a job that failed before its first trial).
    pub trials_run: u32,
    /// Whether the tolerance was reached.
    pub converged: bool,
    /// First trial at which the tolerance was reached (`None` if never).
    pub trials_to_tol: Option<u32>,
    /// Whether the divergence rule fired.
    pub diverged: bool,
    /// Why the job stopped (the engine's termination code: `tolerance`, `max_trials`,
    /// `diverged_threshold`, `diverged_non_finite`, `ill_posed` or `invalid_input`).
    pub termination: String,
    /// Final-trial error per recorded norm.
    pub final_err: Vec<Option<f64>>,
    /// Smallest error over trials per recorded norm.
    pub best_err: Vec<Option<f64>>,
    /// Largest observed ratio ||e_{k+1}|| / max(||e_{k-1}||, ||e_k||).
    pub max_ratio: Option<f64>,
    /// Trials violating ||e_{k+1}|| <= rho_bar max(||e_{k-1}||, ||e_k||) with the re-derived rho_bar.
    pub violations: Option<u32>,
    /// The same count with rho_bar_paper.
    pub violations_paper: Option<u32>,
    /// Kernel that ran the job (`None` if the job failed before one was chosen).
    pub kernel: Option<String>,
    /// Wall time spent on the job, microseconds.
    pub wall_us: u64,
    /// What went wrong, for failed or ill-posed jobs.
    pub error: Option<String>,
}

/// A job's error curve: `trials` rows of the `curves` table. `errors` holds one vector per
/// recorded norm (in [`crate::NormSet`] order), each with one value per trial: norm `j` of
/// trial `k` (1-based, 1 = the initial input's trial) is `errors[j][k - 1]`. That is the
/// runner's layout, so a finished job's curves move into its record without a copy, and each
/// column of the table is one contiguous run per job.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CurveRows {
    /// The job's key.
    pub job_key: JobKey,
    /// Number of trials recorded.
    pub trials: u32,
    /// Errors, one vector of `trials` values per recorded norm.
    pub errors: Vec<Vec<f64>>,
}

impl CurveRows {
    /// An empty curve for `job_key`.
    pub fn new(job_key: JobKey) -> Self {
        Self {
            job_key,
            trials: 0,
            errors: Vec::new(),
        }
    }

    /// Append one trial's errors (one value per recorded norm, in norm order). The first trial
    /// fixes the number of norms; a later trial with more values adds norms that read NaN for
    /// the earlier trials, one with fewer leaves norms short (both then fail
    /// [`JobRecord::validate`]).
    pub fn push_trial(&mut self, errors: &[f64]) {
        while self.errors.len() < errors.len() {
            self.errors.push(vec![f64::NAN; self.trials as usize]);
        }
        for (norm, &v) in self.errors.iter_mut().zip(errors) {
            norm.push(v);
        }
        self.trials += 1;
    }

    /// The errors of trial `trial` (1-based), one per norm, if recorded; `n_norms` is the
    /// study's norm count.
    pub fn trial(&self, trial: u32, n_norms: usize) -> Option<Vec<f64>> {
        if trial == 0 || trial > self.trials || self.errors.len() != n_norms {
            return None;
        }
        let t = trial as usize - 1;
        self.errors
            .iter()
            .map(|norm| norm.get(t).copied())
            .collect()
    }
}

/// One trial's recorded signals: `t.len()` rows of the `signals` table. Multi-channel signals are
/// sample-major (the lifted-vector layout): sample `i`, channel `c` of `y` is `y[i * outputs + c]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SignalRows {
    /// The job's key.
    pub job_key: JobKey,
    /// Trial number (1 = the initial input's trial).
    pub trial: u32,
    /// Sample times, seconds.
    pub t: Vec<f64>,
    /// Reference, `outputs` values per sample.
    pub yd: Vec<f64>,
    /// Output, `outputs` values per sample.
    pub y: Vec<f64>,
    /// Input, `inputs` values per sample.
    pub u: Vec<f64>,
    /// Error yd - y, `outputs` values per sample.
    pub e: Vec<f64>,
}

/// Everything one finished job writes, pushed in one call so that its rows in all three tables are committed
/// together (a job is either wholly committed or wholly absent).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JobRecord {
    /// The `jobs` row.
    pub job: JobRow,
    /// The error curve, if the study records curves.
    pub curve: Option<CurveRows>,
    /// Recorded trials' signals (empty unless the study asks for signals of this job).
    pub signals: Vec<SignalRows>,
}

impl JobRecord {
    /// Check the record against the folder's layout: per-norm lengths, matching keys, signal lengths,
    /// distinct increasing signal trials.
    pub fn validate(&self, schemas: &TableSchemas) -> Result<()> {
        let key = self.job.job_key;
        let bad = |reason: String| StoreError::InvalidRow {
            job_key: job_key_hex(key),
            reason,
        };
        let n = schemas.norms.len();
        if self.job.final_err.len() != n || self.job.best_err.len() != n {
            return Err(bad(format!(
                "final_err has {} and best_err {} values, the study records {n} norms",
                self.job.final_err.len(),
                self.job.best_err.len()
            )));
        }
        if self.job.termination.is_empty() {
            return Err(bad("termination is empty".to_string()));
        }
        if let Some(curve) = &self.curve {
            if curve.job_key != key {
                return Err(bad(format!(
                    "its curve carries key {}",
                    job_key_hex(curve.job_key)
                )));
            }
            if curve.errors.len() != n {
                return Err(bad(format!(
                    "curve has {} norms, the study records {n}",
                    curve.errors.len()
                )));
            }
            if let Some((j, norm)) = (curve.errors.iter().enumerate())
                .find(|(_, norm)| norm.len() != curve.trials as usize)
            {
                return Err(bad(format!(
                    "curve of norm {j} has {} values for {} trials",
                    norm.len(),
                    curve.trials
                )));
            }
        }
        let mut last_trial = 0;
        for s in &self.signals {
            validate_signal(s, key, schemas.layout).map_err(bad)?;
            if s.trial <= last_trial {
                return Err(bad(format!(
                    "signal trials must be increasing, got {} after {last_trial}",
                    s.trial
                )));
            }
            last_trial = s.trial;
        }
        Ok(())
    }
}

fn validate_signal(
    s: &SignalRows,
    key: JobKey,
    layout: SignalLayout,
) -> std::result::Result<(), String> {
    if s.job_key != key {
        return Err(format!("its signals carry key {}", job_key_hex(s.job_key)));
    }
    if s.trial == 0 {
        return Err("signal trial 0 (trials are numbered from 1)".to_string());
    }
    let n = s.t.len();
    for (name, len, per) in [
        ("yd", s.yd.len(), layout.outputs),
        ("y", s.y.len(), layout.outputs),
        ("u", s.u.len(), layout.inputs),
        ("e", s.e.len(), layout.outputs),
    ] {
        if len != n * per {
            return Err(format!(
                "signal {name} of trial {} has {len} values, expected {n} samples x {per} channels",
                s.trial
            ));
        }
    }
    Ok(())
}
