//! The one-job runner and its batched form (ilc-math.md §6 outputs).
//!
//! Trial numbering: trial 1 runs the initial input open loop (so e_1 is the same for
//! every law); trial k+1 >= 2 applies the normalised law with current-trial feedback:
//!
//! ```text
//! w = u_k + Ld1 S e_{k-1} + K1 S e_k + Kd S Δ e_k,   e_{k+1} = S_cl r_{k+1} - T w,   u_{k+1} = w + K2 e_{k+1}
//! ```
//!
//! with r_{k+1} = yd - O x0_{k+1} (minus measurement noise, if configured), S_cl = (I + G K2)^-1.
//! Jobs sharing one [`Operator`] advance together: columns are jobs, one GEMM per trial;
//! a job that stops leaves the batch at once (its column is swapped out).

use crate::bounds::Bounds;
use crate::dense::max_abs_diff;
use crate::error::CoreError;
use crate::kernel::{DenseLifted, TrialKernel};
use crate::law::{E0Convention, Law, NormalisedLaw};
use crate::norm::{sup_norm, Norm};
use crate::operator::Operator;
use crate::rng::Gaussian;
use faer::{Mat, MatRef, Par};

/// Random perturbations of a job (all zero: deterministic).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Perturbation {
    /// Standard deviation of each initial-state component, drawn afresh every trial around x0.
    pub x0_sigma: f64,
    /// Standard deviation of white measurement noise on every output sample of every trial.
    /// The law (and current-trial feedback) sees the noisy error; reported norms use the true error.
    pub noise_sigma: f64,
}

impl Perturbation {
    /// True when both sigmas are zero.
    pub fn is_deterministic(&self) -> bool {
        self.x0_sigma == 0.0 && self.noise_sigma == 0.0
    }
}

/// Stop rules and recording options of a job.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSettings {
    /// Largest number of trials (trial 1 = the initial input's trial); at least 1.
    pub max_trials: usize,
    /// Error tolerance in `tolerance_norm` (>= 0).
    pub tolerance: f64,
    /// The norm the tolerance is measured in.
    pub tolerance_norm: Norm,
    /// Stop at the first trial whose error is within tolerance (otherwise only record it).
    pub stop_at_tolerance: bool,
    /// A trial whose error sup norm exceeds this (absolute) value counts as diverged (> 0, may be inf).
    pub divergence_threshold: f64,
    /// Norms recorded for every trial (curves, final/best, ratio checks).
    pub recorded_norms: Vec<Norm>,
    /// What e_0 is in the first update.
    pub e0: E0Convention,
    /// Trials whose y, u, e are returned in full.
    pub record_signals_trials: Vec<usize>,
    /// Random initial-state error and measurement noise.
    pub perturbation: Perturbation,
    /// Also compute the continuous kernel integrals (adaptive quadrature) for continuous plants.
    pub continuous_integrals: bool,
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            max_trials: 50,
            tolerance: 1e-6,
            tolerance_norm: Norm::Lp(2.0),
            stop_at_tolerance: true,
            divergence_threshold: 1e12,
            recorded_norms: vec![Norm::Lp(1.0), Norm::Lp(2.0), Norm::Sup],
            e0: E0Convention::RepeatFirst,
            record_signals_trials: Vec::new(),
            perturbation: Perturbation::default(),
            continuous_integrals: true,
        }
    }
}

impl RunSettings {
    /// Checks every field's domain.
    pub fn validate(&self) -> Result<(), CoreError> {
        let bad = |field: &'static str, value: String, why: &'static str| {
            Err(CoreError::InvalidSetting { field, value, why })
        };
        if self.max_trials == 0 {
            return bad("max_trials", "0".into(), "at least one trial is needed");
        }
        if !(self.tolerance >= 0.0) {
            return bad("tolerance", self.tolerance.to_string(), "must be >= 0");
        }
        if !(self.divergence_threshold > 0.0) {
            return bad(
                "divergence_threshold",
                self.divergence_threshold.to_string(),
                "must be > 0 (inf disables it)",
            );
        }
        self.tolerance_norm.validate()?;
        for n in &self.recorded_norms {
            n.validate()?;
        }
        let p = self.perturbation;
        if !(p.x0_sigma.is_finite() && p.x0_sigma >= 0.0) {
            return bad(
                "perturbation.x0_sigma",
                p.x0_sigma.to_string(),
                "must be finite and >= 0",
            );
        }
        if !(p.noise_sigma.is_finite() && p.noise_sigma >= 0.0) {
            return bad(
                "perturbation.noise_sigma",
                p.noise_sigma.to_string(),
                "must be finite and >= 0",
            );
        }
        Ok(())
    }
}

/// One resolved job: everything but the operator (which fixes plant, N, lead and K2).
#[derive(Debug, Clone, Copy)]
pub struct JobInput<'a> {
    /// Reference yd, N x m (row i = sample i).
    pub reference: MatRef<'a, f64>,
    /// Initial input u_1, N x r (`None`: zero).
    pub initial_input: Option<MatRef<'a, f64>>,
    /// Nominal initial state x0 (length n; `None`: zero).
    pub x0: Option<&'a [f64]>,
    /// The normalised law; its K2 must equal the operator's.
    pub law: &'a NormalisedLaw,
    /// Stop rules and recording options.
    pub settings: &'a RunSettings,
    /// Seed of the job's random perturbations.
    pub seed: u64,
}

/// Why a job stopped.
#[derive(Debug, Clone, PartialEq)]
pub enum Termination {
    /// The tolerance norm of the error fell to the tolerance at this trial.
    ToleranceReached {
        /// Trial number (1-based).
        trial: usize,
    },
    /// `max_trials` trials ran without another stop rule firing.
    MaxTrials,
    /// An error or input sample became NaN or infinite at this trial.
    DivergedNonFinite {
        /// Trial number.
        trial: usize,
    },
    /// The error's sup norm exceeded the divergence threshold at this trial.
    DivergedThreshold {
        /// Trial number.
        trial: usize,
    },
    /// The job cannot be run as posed (e.g. singular I + D K2); no trial ran.
    IllPosed(CoreError),
    /// The job's inputs do not fit the operator or are invalid; no trial ran.
    InvalidInput(CoreError),
}

impl Termination {
    /// Stable short code: `tolerance`, `max_trials`, `diverged_non_finite`,
    /// `diverged_threshold`, `ill_posed`, `invalid_input`.
    pub fn code(&self) -> &'static str {
        match self {
            Termination::ToleranceReached { .. } => "tolerance",
            Termination::MaxTrials => "max_trials",
            Termination::DivergedNonFinite { .. } => "diverged_non_finite",
            Termination::DivergedThreshold { .. } => "diverged_threshold",
            Termination::IllPosed(_) => "ill_posed",
            Termination::InvalidInput(_) => "invalid_input",
        }
    }
}

/// The empirical check of the theorem's inequality in one Lebesgue norm.
///
/// For trials k+1 >= 2: ratio = ||e_{k+1}|| / max(||e_{k-1}||, ||e_k||) with ||e_0|| := ||e_1||,
/// norms over the controllable samples i >= lam. A violation counts where that rho_bar < 1,
/// rho_minus > 0 and ||e_{k+1}|| > rho_bar max(..) (1 + 1e-9) + floor, floor = 8 N eps times
/// the largest norm seen so far (rounding level). Pairs with both sides at rounding level are skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct RatioCheck {
    /// The norm.
    pub norm: Norm,
    /// Largest observed ratio (NaN if no pair was checked).
    pub max_ratio: f64,
    /// Trial pairs compared.
    pub checked: usize,
    /// Violations of the bound with the re-derived rho_bar.
    pub violations: usize,
    /// Violations of the bound with the printed rho_bar_paper.
    pub violations_paper: usize,
}

/// Full signals of one trial.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialSignals {
    /// Trial number.
    pub trial: usize,
    /// Output y (N x m).
    pub y: Mat<f64>,
    /// Input u (N x r).
    pub u: Mat<f64>,
    /// True error e = yd - y (N x m).
    pub e: Mat<f64>,
}

/// Everything a job reports (ilc-math.md §6).
#[derive(Debug, Clone, PartialEq)]
pub struct JobOutcome {
    /// Why it stopped.
    pub termination: Termination,
    /// Trials run (0 for rejected jobs).
    pub trials_run: usize,
    /// The tolerance was reached.
    pub converged: bool,
    /// First trial within tolerance.
    pub trials_to_tol: Option<usize>,
    /// Non-finite or above the threshold.
    pub diverged: bool,
    /// Trial at which it diverged.
    pub diverged_at: Option<usize>,
    /// The law.
    pub law: Option<Law>,
    /// Lead lam used by the learning terms.
    pub lead: usize,
    /// Relative degree detected from the Markov parameters.
    pub relative_degree: Option<usize>,
    /// The recorded norms, in order.
    pub norms: Vec<Norm>,
    /// `curves[n][t]`: norm n of the error of trial t + 1.
    pub curves: Vec<Vec<f64>>,
    /// Norm of the last trial's error, per recorded norm.
    pub final_norms: Vec<f64>,
    /// Smallest error norm over the trials, per recorded norm.
    pub best_norms: Vec<f64>,
    /// Trial of `best_norms`, per recorded norm.
    pub best_trials: Vec<usize>,
    /// Bounds and spectral radius.
    pub bounds: Bounds,
    /// Same as `bounds.spectral_radius`.
    pub spectral_radius: f64,
    /// Theorem checks, one per recorded Lebesgue norm (Lp, sup).
    pub ratio_checks: Vec<RatioCheck>,
    /// Largest ratio over all `ratio_checks` (NaN if none).
    pub max_ratio: f64,
    /// Sum of violations (re-derived rho_bar) over the recorded norms.
    pub violations: usize,
    /// Sum of violations (printed rho_bar_paper) over the recorded norms.
    pub violations_paper: usize,
    /// Whether the bound's hypotheses hold for the simulated trials: deterministic run, and
    /// for lam > 0 a zero error on the first lam samples.
    pub bound_check_applicable: bool,
    /// Sup of the last trial's error over the first lam (uncontrollable) samples (0 if lam = 0).
    pub uncontrollable_error_sup: f64,
    /// Sup of the last trial's error over the controllable samples.
    pub controllable_error_sup: f64,
    /// Requested trial signals.
    pub signals: Vec<TrialSignals>,
    /// Kernel that ran the trials.
    pub kernel: &'static str,
}

impl JobOutcome {
    /// An outcome for a job that never ran (ill-posed or invalid), with NaN bounds.
    pub fn rejected(termination: Termination, kernel: &'static str) -> Self {
        Self {
            termination,
            trials_run: 0,
            converged: false,
            trials_to_tol: None,
            diverged: false,
            diverged_at: None,
            law: None,
            lead: 0,
            relative_degree: None,
            norms: Vec::new(),
            curves: Vec::new(),
            final_norms: Vec::new(),
            best_norms: Vec::new(),
            best_trials: Vec::new(),
            bounds: Bounds::unavailable(),
            spectral_radius: f64::NAN,
            ratio_checks: Vec::new(),
            max_ratio: f64::NAN,
            violations: 0,
            violations_paper: 0,
            bound_check_applicable: false,
            uncontrollable_error_sup: f64::NAN,
            controllable_error_sup: f64::NAN,
            signals: Vec::new(),
            kernel,
        }
    }
}

/// Runs one job with the dense lifted kernel.
pub fn run_job(op: &Operator, job: &JobInput<'_>) -> JobOutcome {
    run_batch_with_kernel(op, std::slice::from_ref(job), &mut DenseLifted, Par::Seq)
        .pop()
        .expect("one job in, one outcome out")
}

/// Runs jobs sharing `op` together (one GEMM per trial, columns = jobs) with the dense kernel.
/// Outcomes are in input order and equal `run_job`'s to round-off.
pub fn run_batch(op: &Operator, jobs: &[JobInput<'_>], par: Par) -> Vec<JobOutcome> {
    run_batch_with_kernel(op, jobs, &mut DenseLifted, par)
}

/// [`run_batch`] with any [`TrialKernel`]. Deterministic and perturbed jobs advance in two
/// sub-batches (a job's arithmetic does not depend on which other jobs share its batch, up
/// to the GEMM's blocking).
pub fn run_batch_with_kernel(
    op: &Operator,
    jobs: &[JobInput<'_>],
    kernel: &mut dyn TrialKernel,
    par: Par,
) -> Vec<JobOutcome> {
    let mut out: Vec<Option<JobOutcome>> = vec![None; jobs.len()];
    let mut det = Vec::new();
    let mut stoch = Vec::new();
    for (i, job) in jobs.iter().enumerate() {
        match validate_job(op, job) {
            Err(e) => {
                out[i] = Some(JobOutcome::rejected(
                    Termination::InvalidInput(e),
                    kernel.name(),
                ))
            }
            Ok(()) => {
                if job.settings.perturbation.is_deterministic() {
                    det.push(i)
                } else {
                    stoch.push(i)
                }
            }
        }
    }
    for (group, raw) in [(det, false), (stoch, true)] {
        if group.is_empty() {
            continue;
        }
        let results = Batch::new(op, jobs, &group, raw, kernel.name()).run(op, kernel, par);
        for (i, r) in group.into_iter().zip(results) {
            out[i] = Some(r);
        }
    }
    out.into_iter()
        .map(|o| o.expect("every job has an outcome"))
        .collect()
}

/// Checks a job's inputs against the operator.
pub fn validate_job(op: &Operator, job: &JobInput<'_>) -> Result<(), CoreError> {
    let n = op.n_samples();
    let m = op.n_outputs();
    let r = op.n_inputs();
    let shape = |matrix: &'static str,
                 got: MatRef<'_, f64>,
                 rows: usize,
                 cols: usize,
                 why: &'static str| {
        if got.nrows() != rows || got.ncols() != cols {
            Err(CoreError::ShapeMismatch {
                matrix,
                rows: got.nrows(),
                cols: got.ncols(),
                expected_rows: rows,
                expected_cols: cols,
                why,
            })
        } else {
            crate::plant::check_finite(matrix, got)
        }
    };
    shape(
        "reference",
        job.reference,
        n,
        m,
        "the reference is N samples x m outputs",
    )?;
    if let Some(u) = job.initial_input {
        shape(
            "initial_input",
            u,
            n,
            r,
            "the initial input is N samples x r inputs",
        )?;
    }
    if let Some(x0) = job.x0 {
        let x = MatRef::from_column_major_slice(x0, x0.len(), 1);
        shape(
            "x0",
            x,
            op.plant().n_states(),
            1,
            "x0 has one entry per state",
        )?;
    }
    let law = job.law;
    shape("K1", law.k1.as_ref(), r, m, "gains are r x m")?;
    shape("Ld1", law.ld1.as_ref(), r, m, "gains are r x m")?;
    shape(
        "K1 (printed)",
        law.k1_paper.as_ref(),
        r,
        m,
        "gains are r x m",
    )?;
    shape("Lp1", law.lp1.as_ref(), r, m, "gains are r x m")?;
    if let Some(kd) = &law.kd {
        shape("Kd", kd.as_ref(), r, m, "gains are r x m")?;
    }
    shape("K2", law.k2.as_ref(), r, m, "gains are r x m")?;
    let diff = max_abs_diff(law.k2.as_ref(), op.k2());
    if diff > 0.0 {
        return Err(CoreError::FeedbackGainMismatch { max_abs_diff: diff });
    }
    job.settings.validate()
}

/// Per-job bookkeeping (indexed by position in the group, not by batch column).
struct JobState {
    gauss: Gaussian,
    outcome: JobOutcome,
    /// Lebesgue recorded norms: (index into norms, last two controllable-sample norms, max seen).
    ratio_hist: Vec<(usize, f64, f64, f64)>,
    stopped: bool,
}

struct Batch {
    n: usize,
    m: usize,
    r: usize,
    nx: usize,
    raw: bool,
    /// Inputs u_k (N r x J).
    u: Mat<f64>,
    e_prev: Mat<f64>,
    e_cur: Mat<f64>,
    e_new: Mat<f64>,
    /// Stacked [w; r] (raw) or w alone.
    wr: Mat<f64>,
    /// Constant S r term (deterministic jobs).
    sr: Mat<f64>,
    /// Measurement noise of the current trial (raw only).
    noise: Mat<f64>,
    /// Scratch: true error of one job, and x0 draw.
    etrue: Vec<f64>,
    x0: Vec<f64>,
    /// Batch column -> index into `group`.
    col_job: Vec<usize>,
    states: Vec<JobState>,
}

impl Batch {
    fn new(
        op: &Operator,
        jobs: &[JobInput<'_>],
        group: &[usize],
        raw: bool,
        kernel: &'static str,
    ) -> Self {
        let n = op.n_samples();
        let m = op.n_outputs();
        let r = op.n_inputs();
        let nx = op.plant().n_states();
        let j = group.len();
        let lam = op.lead();
        let states = group
            .iter()
            .map(|&gi| {
                let job = &jobs[gi];
                let s = job.settings;
                let bounds = Bounds::compute(op, job.law, s.continuous_integrals);
                let nn = s.recorded_norms.len();
                let mut outcome = JobOutcome::rejected(Termination::MaxTrials, kernel);
                outcome.law = Some(job.law.law);
                outcome.lead = lam;
                outcome.relative_degree = op.relative_degree();
                outcome.norms = s.recorded_norms.clone();
                outcome.curves = (0..nn).map(|_| Vec::with_capacity(s.max_trials)).collect();
                outcome.final_norms = vec![f64::NAN; nn];
                outcome.best_norms = vec![f64::INFINITY; nn];
                outcome.best_trials = vec![0; nn];
                outcome.spectral_radius = bounds.spectral_radius;
                outcome.bounds = bounds;
                outcome.bound_check_applicable = s.perturbation.is_deterministic();
                outcome.ratio_checks = s
                    .recorded_norms
                    .iter()
                    .filter(|nm| nm.is_lebesgue())
                    .map(|&norm| RatioCheck {
                        norm,
                        max_ratio: f64::NAN,
                        checked: 0,
                        violations: 0,
                        violations_paper: 0,
                    })
                    .collect();
                let ratio_hist = s
                    .recorded_norms
                    .iter()
                    .enumerate()
                    .filter(|(_, nm)| nm.is_lebesgue())
                    .map(|(i, _)| (i, f64::NAN, f64::NAN, 0.0))
                    .collect();
                let mut trials: Vec<usize> = s.record_signals_trials.clone();
                trials.sort_unstable();
                trials.dedup();
                outcome.signals = trials
                    .into_iter()
                    .filter(|&t| t >= 1 && t <= s.max_trials)
                    .map(|trial| TrialSignals {
                        trial,
                        y: Mat::zeros(n, m),
                        u: Mat::zeros(n, r),
                        e: Mat::zeros(n, m),
                    })
                    .collect();
                JobState {
                    gauss: Gaussian::new(job.seed),
                    outcome,
                    ratio_hist,
                    stopped: false,
                }
            })
            .collect();
        Self {
            n,
            m,
            r,
            nx,
            raw,
            u: Mat::zeros(n * r, j),
            e_prev: Mat::zeros(n * m, j),
            e_cur: Mat::zeros(n * m, j),
            e_new: Mat::zeros(n * m, j),
            wr: Mat::zeros(n * r + if raw { n * m } else { 0 }, j),
            sr: Mat::zeros(if raw { 0 } else { n * m }, j),
            noise: Mat::zeros(if raw { n * m } else { 0 }, j),
            etrue: vec![0.0; n * m],
            x0: vec![0.0; nx],
            col_job: (0..j).collect(),
            states,
        }
    }

    /// Fills `self.x0` with this trial's initial state and writes r = yd - O x0 - v into
    /// `dst` (and v into the noise buffer) for batch column `c`.
    fn fill_reference(&mut self, op: &Operator, job: &JobInput<'_>, c: usize, dst_is_wr: bool) {
        let (n, m, nx) = (self.n, self.m, self.nx);
        let p = job.settings.perturbation;
        let st = &mut self.states[self.col_job[c]];
        for (k, x) in self.x0.iter_mut().enumerate() {
            let nominal = job.x0.map_or(0.0, |x0| x0[k]);
            *x = if p.x0_sigma > 0.0 {
                nominal + p.x0_sigma * st.gauss.next()
            } else {
                nominal
            };
        }
        let free = op.free_response();
        let offset = if dst_is_wr { n * self.r } else { 0 };
        let dst: &mut [f64] = if dst_is_wr {
            &mut self.wr.col_as_slice_mut(c)[offset..]
        } else {
            self.e_prev.col_as_slice_mut(c)
        };
        for i in 0..n {
            for a in 0..m {
                let row = i * m + a;
                let mut v = job.reference[(i, a)];
                for (k, &x) in self.x0.iter().enumerate().take(nx) {
                    v -= free[(row, k)] * x;
                }
                dst[row] = v;
            }
        }
        if self.raw && p.noise_sigma > 0.0 {
            let noise = self.noise.col_as_slice_mut(c);
            for (d, v) in dst.iter_mut().zip(noise.iter_mut()) {
                *v = p.noise_sigma * st.gauss.next();
                *d -= *v;
            }
        }
    }

    fn run(self, _op: &Operator, _kernel: &mut dyn TrialKernel, _par: Par) -> Vec<JobOutcome> {
        // Skeleton: the trial loop lands in the next commit.
        self.states.into_iter().map(|s| s.outcome).collect()
    }
}
