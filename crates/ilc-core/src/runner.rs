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
use crate::norm::{sample_maxima, Norm};
use crate::operator::Operator;
use crate::rng::Gaussian;
use faer::{Mat, MatRef, Par};

mod lane_book;
mod lanes;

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
        if self.tolerance.is_nan() || self.tolerance < 0.0 {
            return bad("tolerance", self.tolerance.to_string(), "must be >= 0");
        }
        if self.divergence_threshold.is_nan() || self.divergence_threshold <= 0.0 {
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

impl TrialSignals {
    /// Fills the trial's signals from its true error and input, given by their sample-major row
    /// index (i m + a, i r + k); y = yd - e.
    pub(crate) fn fill(
        &mut self,
        reference: MatRef<'_, f64>,
        e: impl Fn(usize) -> f64,
        u: impl Fn(usize) -> f64,
    ) {
        let (n, m, r) = (self.e.nrows(), self.e.ncols(), self.u.ncols());
        for i in 0..n {
            for a in 0..m {
                let ei = e(i * m + a);
                self.e[(i, a)] = ei;
                self.y[(i, a)] = reference[(i, a)] - ei;
            }
            for k in 0..r {
                self.u[(i, k)] = u(i * r + k);
            }
        }
    }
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
    run_batch_with_kernel(
        op,
        std::slice::from_ref(job),
        &mut DenseLifted::new(),
        Par::Seq,
    )
    .pop()
    .expect("one job in, one outcome out")
}

/// Runs jobs sharing `op` together (one GEMM per block of jobs per trial, columns = jobs)
/// with the dense kernel. Outcomes are in input order and bit-identical to `run_job`'s
/// (the kernel's arithmetic per job does not depend on the batch).
pub fn run_batch(op: &Operator, jobs: &[JobInput<'_>], par: Par) -> Vec<JobOutcome> {
    run_batch_with_kernel(op, jobs, &mut DenseLifted::new(), par)
}

/// [`run_batch`] with any [`TrialKernel`]. Deterministic and perturbed jobs advance in two
/// sub-batches; with the built-in kernels a job's arithmetic does not depend on which other
/// jobs share its batch, so its outcome is bit-identical to running it alone.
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
        let members: Vec<&JobInput<'_>> = group.iter().map(|&i| &jobs[i]).collect();
        let lane_path = match kernel.lanes() {
            Some(ss) if !raw => lanes::switches(&members).map(|sw| (ss, sw)),
            _ => None,
        };
        let results = match lane_path {
            Some((ss, sw)) => lanes::run(op, ss, &members, sw, kernel.name()),
            None => {
                let stacked = raw || kernel.prefers_stacked();
                Batch::new(op, members, raw, stacked, kernel.name()).run(op, kernel, par)
            }
        };
        for (i, r) in group.into_iter().zip(results) {
            out[i] = Some(r);
        }
    }
    out.into_iter()
        .map(|o| o.expect("every job has an outcome"))
        .collect()
}

/// The reference term r = yd - O x0 of a job for the initial state `x0` (sample-major, N m values).
fn reference_term(op: &Operator, job: &JobInput<'_>, x0: &[f64], dst: &mut [f64]) {
    let (n, m) = (op.n_samples(), op.n_outputs());
    let dst = &mut dst[..n * m];
    // dst = yd, sample-major (row i * m + a), from yd's columns.
    for a in 0..m {
        for (d, &y) in dst[a..]
            .iter_mut()
            .step_by(m)
            .zip(job.reference.col(a).iter())
        {
            *d = y;
        }
    }
    // O x0 = 0: r is yd exactly (subtracting the zero products could only flip the sign of a
    // zero), without N m n reads of O.
    if x0.iter().all(|&x| x == 0.0) {
        return;
    }
    // dst(row) -= O(row, k) x0(k) for k = 0, 1, ..: per row the same operations in the same
    // order as a row-by-row dot product, one contiguous column of O at a time.
    let free = op.free_response();
    for (k, &x) in x0.iter().enumerate() {
        for (d, &f) in dst.iter_mut().zip(free.col(k).iter()) {
            *d -= f * x;
        }
    }
}

/// Relative tolerance within which a job's K2 must equal its operator's K2.
pub const K2_MATCH_TOL: f64 = 1e-12;

/// Checks a job's inputs against the operator (shapes, finiteness, K2 equal to the
/// operator's within [`K2_MATCH_TOL`], settings).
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
        shape("x0", x, op.n_states(), 1, "x0 has one entry per state")?;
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
    // K2 built from different (Lp2, Ld2) pairs may differ from the operator's in the last
    // bits; the operator's K2 is the one applied.
    let diff = max_abs_diff(law.k2.as_ref(), op.k2());
    if diff.is_nan() || diff > K2_MATCH_TOL * crate::dense::max_abs(op.k2()).max(1.0) {
        return Err(CoreError::FeedbackGainMismatch { max_abs_diff: diff });
    }
    job.settings.validate()
}

/// Per-job bookkeeping (indexed by position in the group, not by batch column).
struct JobState {
    gauss: Gaussian,
    outcome: JobOutcome,
    /// For each ratio check: the index of its norm among the recorded norms.
    ratio_idx: Vec<usize>,
    /// For each ratio check: its running state (written into `outcome.ratio_checks` by
    /// [`Self::finish`]).
    ratios: Vec<RatioLanes<1>>,
    /// The bounds the ratio checks compare with.
    ratio_bounds: RatioBounds<1>,
    /// Row-major r x m gains [Ld1, K1, Kd / dt (PD only)], flattened once per job.
    gains: Vec<f64>,
    /// Recorded norm that equals the sup norm / the tolerance norm, if any (reused, not recomputed).
    sup_idx: Option<usize>,
    tol_idx: Option<usize>,
}

/// Jobs of one group advancing together; columns of every buffer are jobs.
struct Batch<'j, 'a> {
    jobs: Vec<&'j JobInput<'a>>,
    n: usize,
    m: usize,
    r: usize,
    lam: usize,
    dt: f64,
    raw: bool,
    /// `wr` stacks [w; r] and trials run the kernel's stacked pass (always for `raw`; for
    /// deterministic jobs when the kernel prefers it, with r filled once).
    stacked: bool,
    /// Inputs u_k (N r x J).
    u: Mat<f64>,
    e_prev: Mat<f64>,
    e_cur: Mat<f64>,
    e_new: Mat<f64>,
    /// [w; r] (stacked) or w alone.
    wr: Mat<f64>,
    /// Constant S r term (not stacked).
    sr: Mat<f64>,
    /// Measurement noise of the current trial (raw with noise only).
    noise: Mat<f64>,
    /// Scratch: the true error of one job; the x0 draw.
    etrue: Vec<f64>,
    /// Scratch: per-sample maxima of one job's true error.
    amax: Vec<f64>,
    x0: Vec<f64>,
    /// Batch column -> job index in `jobs`.
    col_job: Vec<usize>,
    active: usize,
    states: Vec<JobState>,
}

impl<'j, 'a> Batch<'j, 'a> {
    fn new(
        op: &Operator,
        jobs: Vec<&'j JobInput<'a>>,
        raw: bool,
        stacked: bool,
        kernel: &'static str,
    ) -> Self {
        let n = op.n_samples();
        let m = op.n_outputs();
        let r = op.n_inputs();
        let nx = op.n_states();
        let j = jobs.len();
        let lam = op.lead();
        let states = jobs.iter().map(|job| new_state(op, job, kernel)).collect();
        let any_noise = jobs
            .iter()
            .any(|jb| jb.settings.perturbation.noise_sigma > 0.0);
        Self {
            jobs,
            n,
            m,
            r,
            lam,
            dt: op.dt(),
            raw,
            stacked,
            u: Mat::zeros(n * r, j),
            e_prev: Mat::zeros(n * m, j),
            e_cur: Mat::zeros(n * m, j),
            e_new: Mat::zeros(n * m, j),
            wr: Mat::zeros(n * r + if stacked { n * m } else { 0 }, j),
            sr: Mat::zeros(if stacked { 0 } else { n * m }, j),
            noise: Mat::zeros(if raw && any_noise { n * m } else { 0 }, j),
            etrue: vec![0.0; n * m],
            amax: vec![0.0; n],
            x0: vec![0.0; nx],
            col_job: (0..j).collect(),
            active: j,
            states,
        }
    }

    /// Draws this trial's x0 (and noise) for column `c` and writes r = yd - O x0 - v into
    /// rows `offset..offset + N m` of column `c` of `wr` (`to_wr`) or of `e_new`.
    fn fill_reference(&mut self, op: &Operator, c: usize, to_wr: bool) {
        let n = self.n;
        let ji = self.col_job[c];
        let job = self.jobs[ji];
        let p = job.settings.perturbation;
        let st = &mut self.states[ji];
        for (k, x) in self.x0.iter_mut().enumerate() {
            let nominal = job.x0.map_or(0.0, |x0| x0[k]);
            *x = if p.x0_sigma > 0.0 {
                nominal + p.x0_sigma * st.gauss.sample()
            } else {
                nominal
            };
        }
        let dst: &mut [f64] = if to_wr {
            &mut self.wr.col_as_slice_mut(c)[n * self.r..]
        } else {
            self.e_new.col_as_slice_mut(c)
        };
        reference_term(op, job, &self.x0, dst);
        if p.noise_sigma > 0.0 {
            let noise = self.noise.col_as_slice_mut(c);
            for (d, v) in dst.iter_mut().zip(noise.iter_mut()) {
                *v = p.noise_sigma * st.gauss.sample();
                *d -= *v;
            }
        }
    }

    fn run(mut self, op: &Operator, kernel: &mut dyn TrialKernel, par: Par) -> Vec<JobOutcome> {
        let (n, m, r) = (self.n, self.m, self.r);
        let nr = n * r;
        // Trial 1: open loop with the initial input.
        for c in 0..self.active {
            let job = self.jobs[self.col_job[c]];
            let ucol = self.u.col_as_slice_mut(c);
            match job.initial_input {
                Some(u1) => {
                    for i in 0..n {
                        for k in 0..r {
                            ucol[i * r + k] = u1[(i, k)];
                        }
                    }
                }
                None => ucol.fill(0.0),
            }
            self.fill_reference(op, c, false);
        }
        if !self.stacked {
            // The reference term is constant over trials: S r once per job.
            kernel.apply_s(op, self.e_new.as_ref(), self.sr.as_mut(), par);
        } else if !self.raw {
            // Constant r below w, once (columns move with their job when jobs leave).
            let rows = self.wr.nrows();
            self.wr
                .as_mut()
                .subrows_mut(nr, rows - nr)
                .copy_from(self.e_new.as_ref());
        }
        // e_1 = r - G u_1: e_new already holds r, so copy it to e_cur and run the kernel.
        self.e_cur.as_mut().copy_from(self.e_new.as_ref());
        kernel.open_loop(
            op,
            self.u.as_ref(),
            self.e_cur.as_ref(),
            self.e_new.as_mut(),
            par,
        );
        self.after_trial(1);

        let k2m = op.k2();
        let k2_flat: Vec<f64> = (0..r)
            .flat_map(|k| (0..m).map(move |a| k2m[(k, a)]))
            .collect();
        let mut trial = 1;
        while self.active > 0 {
            trial += 1;
            let j = self.active;
            for c in 0..j {
                self.learning_input(c, trial);
                if self.raw {
                    self.fill_reference(op, c, true);
                }
            }
            if self.stacked {
                kernel.closed_loop_stacked(
                    op,
                    self.wr.as_ref().subcols(0, j),
                    self.e_new.as_mut().subcols_mut(0, j),
                    par,
                );
            } else {
                kernel.closed_loop(
                    op,
                    self.wr.as_ref().subcols(0, j),
                    self.sr.as_ref().subcols(0, j),
                    self.e_new.as_mut().subcols_mut(0, j),
                    par,
                );
            }
            // u_{k+1} = w + K2 e_{k+1} (K2 flattened row-major once per run), fused
            // multiply-adds in the recursion's order.
            for c in 0..j {
                let (w, e) = (&self.wr.col_as_slice(c)[..nr], self.e_new.col_as_slice(c));
                let u = self.u.col_as_slice_mut(c);
                next_inputs(n, m, r, &k2_flat, w, e, u);
            }
            self.after_trial(trial);
        }
        self.states.into_iter().map(|s| s.outcome).collect()
    }

    /// w = u_k + Ld1 S e_{k-1} + K1 S e_k + Kd S Δ e_k into rows 0..N r of `wr[:, c]`.
    /// `e_prev`/`e_cur` hold the measured errors of trials k-1 and k.
    fn learning_input(&mut self, c: usize, trial: usize) {
        let (n, m, r, lam) = (self.n, self.m, self.r, self.lam);
        let ji = self.col_job[c];
        let job = self.jobs[ji];
        let u = self.u.col_as_slice(c);
        let ecur = self.e_cur.col_as_slice(c);
        // For the first update e_0 is given by the convention.
        let eprev: &[f64] = if trial == 2 && job.settings.e0 == E0Convention::RepeatFirst {
            ecur
        } else {
            self.e_prev.col_as_slice(c)
        };
        let use_prev = !(trial == 2 && job.settings.e0 == E0Convention::Zero);
        let g = &self.states[ji].gains;
        let rm = r * m;
        let (ld1, k1, kd) = (&g[..rm], &g[rm..2 * rm], &g[2 * rm..]);
        let w = &mut self.wr.col_as_slice_mut(c)[..n * r];
        let gains = LearningGains { ld1, k1, kd };
        learn(n, m, r, lam, gains, u, ecur, eprev, use_prev, w);
    }

    /// Evaluates the trial just computed in `e_new` for every active column, applies the
    /// stop rules, rotates the error buffers and removes stopped jobs from the batch.
    fn after_trial(&mut self, trial: usize) {
        let (n, m, lam, dt) = (self.n, self.m, self.lam, self.dt);
        let mut c = 0;
        // Rotate first: e_prev <- e_cur, e_cur <- e_new (the measured errors).
        std::mem::swap(&mut self.e_prev, &mut self.e_cur);
        std::mem::swap(&mut self.e_cur, &mut self.e_new);
        while c < self.active {
            let ji = self.col_job[c];
            let job = self.jobs[ji];
            let s = job.settings;
            // True error = measured + noise.
            let emeas = self.e_cur.col_as_slice(c);
            let etrue: &[f64] = if self.noise.nrows() > 0 && s.perturbation.noise_sigma > 0.0 {
                let v = self.noise.col_as_slice(c);
                for ((t, e), vv) in self.etrue.iter_mut().zip(emeas).zip(v) {
                    *t = e + vv;
                }
                &self.etrue
            } else {
                emeas
            };
            // Per-sample maxima once; every norm of this trial reads them.
            sample_maxima(etrue, m, &mut self.amax);
            let ucol = self.u.col_as_slice(c);
            let st = &mut self.states[ji];
            // Requested signals.
            if let Some(sig) = st.outcome.signals.iter_mut().find(|t| t.trial == trial) {
                sig.fill(job.reference, |row| etrue[row], |row| ucol[row]);
            }
            let u_finite = ucol.iter().all(|x| x.is_finite());
            let mut norms = Maxima {
                amax: &self.amax,
                lam,
                dt,
            };
            match st.record_trial(s, trial, lam, n, &mut norms, u_finite) {
                None => c += 1,
                Some(t) => {
                    st.finish(t, trial);
                    self.remove_column(c);
                }
            }
        }
    }

    /// Swaps column `c` with the last active column and shrinks the batch.
    fn remove_column(&mut self, c: usize) {
        let last = self.active - 1;
        if c != last {
            for buf in [
                &mut self.u,
                &mut self.e_prev,
                &mut self.e_cur,
                &mut self.e_new,
                &mut self.wr,
                &mut self.sr,
                &mut self.noise,
            ] {
                if buf.nrows() > 0 {
                    let (left, right) = buf.as_mut().split_at_col_mut(last);
                    faer::perm::swap_cols(left.col_mut(c), right.col_mut(0));
                }
            }
            self.col_job.swap(c, last);
        }
        self.active = last;
    }
}

/// Which samples of a trial's error a norm is taken over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Samples {
    /// All N samples.
    All,
    /// The controllable samples i >= lam.
    Controllable,
    /// The first lam samples.
    Uncontrollable,
}

/// The norms of one trial's (true) error of one job, as the bookkeeping asks for them; the
/// job-major path evaluates them from per-sample maxima, the lane path from its accumulators.
pub(crate) trait TrialNorms {
    /// `norm` of the error over `part`, bit for bit [`Norm::eval_maxima`] of the per-sample
    /// maxima of those samples.
    fn eval(&mut self, norm: Norm, part: Samples) -> f64;
}

/// [`TrialNorms`] from the per-sample maxima of the whole trial.
struct Maxima<'a> {
    amax: &'a [f64],
    lam: usize,
    dt: f64,
}

impl TrialNorms for Maxima<'_> {
    fn eval(&mut self, norm: Norm, part: Samples) -> f64 {
        let a = match part {
            Samples::All => self.amax,
            Samples::Controllable => &self.amax[self.lam..],
            Samples::Uncontrollable => &self.amax[..self.lam],
        };
        norm.eval_maxima(a, self.dt)
    }
}

impl JobState {
    /// Records trial `trial` of the job (curves, final/best norms, the theorem check on the
    /// controllable samples) and applies the stop rules: divergence, tolerance, trial budget.
    /// Returns why the job stops after this trial, if it does.
    pub(crate) fn record_trial(
        &mut self,
        s: &RunSettings,
        trial: usize,
        lam: usize,
        n_samples: usize,
        norms: &mut impl TrialNorms,
        u_finite: bool,
    ) -> Option<Termination> {
        let floor_factor = 8.0 * n_samples as f64 * f64::EPSILON;
        let st = self;
        let out = &mut st.outcome;
        out.trials_run = trial;
        // `final_norms` holds this trial's recorded norms from here on: the checks below read
        // them there (one index, not two into `curves`).
        let recorded = s.recorded_norms.iter().zip(out.curves.iter_mut());
        let kept = out.final_norms.iter_mut().zip(out.best_norms.iter_mut());
        for ((norm, curve), ((fin, best), best_trial)) in
            recorded.zip(kept.zip(out.best_trials.iter_mut()))
        {
            let v = norms.eval(*norm, Samples::All);
            curve.push(v);
            *fin = v;
            if v < *best {
                *best = v;
                *best_trial = trial;
            }
        }
        let now = &out.final_norms;
        // Without a lead no sample is uncontrollable: the sup of none is +0 (what
        // `Norm::eval_maxima(&[], dt)` gives; tested), without a call per trial.
        out.uncontrollable_error_sup = if lam == 0 {
            0.0
        } else {
            norms.eval(Norm::Sup, Samples::Uncontrollable)
        };
        // Without a lead every sample is controllable: reuse the recorded sup norm.
        out.controllable_error_sup = match st.sup_idx {
            Some(k) if lam == 0 => now[k],
            _ => norms.eval(Norm::Sup, Samples::Controllable),
        };
        if lam > 0 && out.uncontrollable_error_sup != 0.0 {
            out.bound_check_applicable = false;
        }
        // Theorem check on the controllable samples.
        let checks = out.ratio_checks.iter().zip(&st.ratio_idx);
        for ((check, &k), ratio) in checks.zip(st.ratios.iter_mut()) {
            let v = if lam == 0 {
                now[k]
            } else {
                norms.eval(check.norm, Samples::Controllable)
            };
            ratio.step(&[v], trial, floor_factor, &st.ratio_bounds);
        }
        let sup = match st.sup_idx {
            Some(k) => now[k],
            None => norms.eval(Norm::Sup, Samples::All),
        };
        let tol_value = || match st.tol_idx {
            Some(k) => now[k],
            None => norms.eval(s.tolerance_norm, Samples::All),
        };
        let stop = stop_rule(s, trial, sup, u_finite, tol_value, &mut out.trials_to_tol);
        out.converged = out.trials_to_tol.is_some();
        stop
    }

    /// Ends the job after `trial` with termination `t`.
    pub(crate) fn finish(&mut self, t: Termination, trial: usize) {
        let out = &mut self.outcome;
        for (check, ratio) in out.ratio_checks.iter_mut().zip(&self.ratios) {
            ratio.write(0, check);
        }
        // The theorem check's totals over its norms (each check's own counts are per trial).
        out.max_ratio = out
            .ratio_checks
            .iter()
            .map(|c| c.max_ratio)
            .fold(f64::NAN, f64::max);
        out.violations = out.ratio_checks.iter().map(|c| c.violations).sum();
        out.violations_paper = out.ratio_checks.iter().map(|c| c.violations_paper).sum();
        if matches!(
            t,
            Termination::DivergedNonFinite { .. } | Termination::DivergedThreshold { .. }
        ) {
            out.diverged = true;
            out.diverged_at = Some(trial);
        }
        out.termination = t;
        // Trials after this one never run: drop their (preallocated) signal buffers.
        out.signals.retain(|sig| sig.trial <= trial);
    }
}

/// The bounds of Theorem 1 that the ratio checks of `W` jobs (lanes) compare with: whether each
/// applies (rho_minus > 0 and rho_bar < 1), and rho_bar, re-derived and as printed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RatioBounds<const W: usize> {
    ok: [bool; W],
    rho_bar: [f64; W],
    ok_paper: [bool; W],
    rho_bar_paper: [f64; W],
}

impl<const W: usize> RatioBounds<W> {
    /// No bound applies in any lane.
    pub(crate) fn none() -> Self {
        Self {
            ok: [false; W],
            rho_bar: [f64::NAN; W],
            ok_paper: [false; W],
            rho_bar_paper: [f64::NAN; W],
        }
    }

    /// Lane `l` compares with the job's bounds `b`.
    pub(crate) fn set(&mut self, l: usize, b: &Bounds) {
        self.ok[l] = b.rho_minus > 0.0 && b.rho_bar < 1.0;
        self.rho_bar[l] = b.rho_bar;
        self.ok_paper[l] = b.rho_minus_paper > 0.0 && b.rho_bar_paper < 1.0;
        self.rho_bar_paper[l] = b.rho_bar_paper;
    }
}

/// The running state of one [`RatioCheck`] of `W` jobs (lanes), a field per array: ||e_{k-1}||,
/// ||e_k||, the largest finite norm so far and the check's counts. One implementation of the
/// check for both paths: the job-major path keeps one lane per job, the lane path one per
/// block of jobs, where the lane loop has no branch and vectorises.
#[derive(Debug, Clone)]
pub(crate) struct RatioLanes<const W: usize> {
    prev: [f64; W],
    cur: [f64; W],
    largest: [f64; W],
    max_ratio: [f64; W],
    checked: [usize; W],
    violations: [usize; W],
    violations_paper: [usize; W],
}

impl<const W: usize> RatioLanes<W> {
    /// Before trial 1.
    pub(crate) fn new() -> Self {
        Self {
            prev: [f64::NAN; W],
            cur: [f64::NAN; W],
            largest: [0.0; W],
            max_ratio: [f64::NAN; W],
            checked: [0; W],
            violations: [0; W],
            violations_paper: [0; W],
        }
    }

    /// Takes trial `trial`'s norms `v` of every lane (see [`RatioCheck`] for the check).
    #[inline(always)]
    pub(crate) fn step(
        &mut self,
        v: &[f64; W],
        trial: usize,
        floor_factor: f64,
        b: &RatioBounds<W>,
    ) {
        if trial == 1 {
            // ||e_0|| := ||e_1|| (for e_0 = 0 the max is ||e_1|| as well).
            self.prev = *v;
            self.cur = *v;
            self.largest = *v;
            return;
        }
        // Without branches (selects and masks), so the lane loop vectorises; the same values
        // as testing each condition in turn.
        for l in 0..W {
            let v = v[l];
            let den = self.prev[l].max(self.cur[l]);
            let largest = self.largest[l].max(v);
            let floor = floor_factor * largest;
            let checked = (v > floor) | (den > floor) | !v.is_finite();
            let ratio = v / den;
            let max = self.max_ratio[l];
            let higher = max.is_nan() | (ratio > max);
            self.max_ratio[l] = if checked & higher { ratio } else { max };
            self.checked[l] += usize::from(checked);
            let nan = v.is_nan();
            let above = |ok: bool, rho_bar: f64| {
                checked & ok & (nan | (v > rho_bar * den * (1.0 + 1e-9) + floor))
            };
            self.violations[l] += usize::from(above(b.ok[l], b.rho_bar[l]));
            self.violations_paper[l] += usize::from(above(b.ok_paper[l], b.rho_bar_paper[l]));
            self.prev[l] = self.cur[l];
            self.cur[l] = v;
            self.largest[l] = if v.is_finite() {
                largest
            } else {
                self.largest[l]
            };
        }
    }

    /// Lane `l`'s state, as one job's.
    pub(crate) fn lane(&self, l: usize) -> RatioLanes<1> {
        RatioLanes {
            prev: [self.prev[l]],
            cur: [self.cur[l]],
            largest: [self.largest[l]],
            max_ratio: [self.max_ratio[l]],
            checked: [self.checked[l]],
            violations: [self.violations[l]],
            violations_paper: [self.violations_paper[l]],
        }
    }

    /// Lane `l`'s results into its job's `check`.
    fn write(&self, l: usize, check: &mut RatioCheck) {
        check.max_ratio = self.max_ratio[l];
        check.checked = self.checked[l];
        check.violations = self.violations[l];
        check.violations_paper = self.violations_paper[l];
    }
}

/// The stop rules after trial `trial` of a job, in order: a non-finite error (`sup`, its sup norm)
/// or input, a sup norm above the divergence threshold, the tolerance (`tol_value`, read only if
/// neither stopped it; the first trial within it goes into `trials_to_tol`, a stop only with
/// `stop_at_tolerance`), the trial budget. The one place they are written (both paths).
#[inline(always)]
pub(crate) fn stop_rule(
    s: &RunSettings,
    trial: usize,
    sup: f64,
    u_finite: bool,
    tol_value: impl FnOnce() -> f64,
    trials_to_tol: &mut Option<usize>,
) -> Option<Termination> {
    let mut stop = None;
    if !sup.is_finite() || !u_finite {
        stop = Some(Termination::DivergedNonFinite { trial });
    } else if sup > s.divergence_threshold {
        stop = Some(Termination::DivergedThreshold { trial });
    } else if tol_value() <= s.tolerance && trials_to_tol.is_none() {
        *trials_to_tol = Some(trial);
        if s.stop_at_tolerance {
            stop = Some(Termination::ToleranceReached { trial });
        }
    }
    if stop.is_none() && trial >= s.max_trials {
        stop = Some(Termination::MaxTrials);
    }
    stop
}

/// Defines `fn $entry(args..)`, which runs the `#[inline(always)]` function `$body` compiled
/// with FMA when this CPU has it: the runner's `mul_add`s are then one instruction each
/// (otherwise a library call: correct, slower). std caches the feature detection.
macro_rules! fma_dispatch {
    ($(#[$doc:meta])* fn $entry:ident => $body:ident ($($arg:ident: $ty:ty),* $(,)?)) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        fn $entry($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                /// `$body` compiled with FMA.
                ///
                /// # Safety
                /// The CPU must have FMA.
                #[target_feature(enable = "fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn with_fma($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has FMA (checked just above).
                    return unsafe { with_fma($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

/// One job's row-major r x m learning gains: Ld1, K1 and Kd / dt (empty without a PD term).
#[derive(Clone, Copy)]
struct LearningGains<'g> {
    ld1: &'g [f64],
    k1: &'g [f64],
    kd: &'g [f64],
}

/// w = u_k + K1 e_k + Ld1 e_{k-1} + Kd (e_k(i) - e_k(i - 1)), each sample led by lam, as a
/// chain of fused multiply-adds from u_k(i) (the lane path's order, so both paths give the same
/// bits); the last lam samples keep w = u_k.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn learn_body(
    n: usize,
    m: usize,
    r: usize,
    lam: usize,
    g: LearningGains<'_>,
    u: &[f64],
    ecur: &[f64],
    eprev: &[f64],
    use_prev: bool,
    w: &mut [f64],
) {
    let has_kd = !g.kd.is_empty();
    w.copy_from_slice(&u[..n * r]);
    if m == 1 && r == 1 {
        // The same chain with scalar gains (the common case, kept a tight loop).
        let (k, l, d) = (g.k1[0], g.ld1[0], if has_kd { g.kd[0] } else { 0.0 });
        for (i, wi) in w.iter_mut().enumerate().take(n - lam) {
            let src = i + lam;
            let ek = ecur[src];
            let mut s = k.mul_add(ek, *wi);
            if use_prev {
                s = l.mul_add(eprev[src], s);
            }
            if has_kd {
                let before = if src > 0 { ecur[src - 1] } else { 0.0 };
                s = d.mul_add(ek - before, s);
            }
            *wi = s;
        }
        return;
    }
    for i in 0..n - lam {
        let src = i + lam;
        let ec = &ecur[src * m..(src + 1) * m];
        let ep = &eprev[src * m..(src + 1) * m];
        for k in 0..r {
            let row = k * m;
            let mut s = w[i * r + k];
            for (&gain, &x) in g.k1[row..row + m].iter().zip(ec) {
                s = gain.mul_add(x, s);
            }
            if use_prev {
                for (&gain, &x) in g.ld1[row..row + m].iter().zip(ep) {
                    s = gain.mul_add(x, s);
                }
            }
            if has_kd {
                for a in 0..m {
                    let before = if src > 0 {
                        ecur[(src - 1) * m + a]
                    } else {
                        0.0
                    };
                    s = g.kd[row + a].mul_add(ec[a] - before, s);
                }
            }
            w[i * r + k] = s;
        }
    }
}

/// u_{k+1} = w + K2 e_{k+1}, a fused multiply-add chain per input from w (the recursion's
/// order: [`crate::kernel::StateSpaceLanes`] forms the plant input the same way).
#[inline(always)]
fn next_inputs_body(n: usize, m: usize, r: usize, k2: &[f64], w: &[f64], e: &[f64], u: &mut [f64]) {
    if m == 1 && r == 1 {
        let g = k2[0];
        for ((ui, wi), ei) in u.iter_mut().zip(&w[..n]).zip(e) {
            *ui = g.mul_add(*ei, *wi);
        }
        return;
    }
    for i in 0..n {
        let ei = &e[i * m..(i + 1) * m];
        for k in 0..r {
            let mut s = w[i * r + k];
            for (a, ea) in ei.iter().enumerate() {
                s = k2[k * m + a].mul_add(*ea, s);
            }
            u[i * r + k] = s;
        }
    }
}

fma_dispatch!(
    /// [`learn_body`] with FMA when the CPU has it.
    fn learn => learn_body(
        n: usize,
        m: usize,
        r: usize,
        lam: usize,
        g: LearningGains<'_>,
        u: &[f64],
        ecur: &[f64],
        eprev: &[f64],
        use_prev: bool,
        w: &mut [f64],
    )
);

fma_dispatch!(
    /// [`next_inputs_body`] with FMA when the CPU has it.
    fn next_inputs => next_inputs_body(
        n: usize,
        m: usize,
        r: usize,
        k2: &[f64],
        w: &[f64],
        e: &[f64],
        u: &mut [f64],
    )
);

fn new_state(op: &Operator, job: &JobInput<'_>, kernel: &'static str) -> JobState {
    let (n, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
    let s = job.settings;
    let bounds = Bounds::compute(op, job.law, s.continuous_integrals);
    let nn = s.recorded_norms.len();
    let mut outcome = JobOutcome::rejected(Termination::MaxTrials, kernel);
    outcome.law = Some(job.law.law);
    outcome.lead = op.lead();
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
    let ratio_idx: Vec<usize> = s
        .recorded_norms
        .iter()
        .enumerate()
        .filter(|(_, nm)| nm.is_lebesgue())
        .map(|(i, _)| i)
        .collect();
    let ratios = vec![RatioLanes::new(); ratio_idx.len()];
    let mut ratio_bounds = RatioBounds::none();
    ratio_bounds.set(0, &outcome.bounds);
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
    let law = job.law;
    let flat = |k: &Mat<f64>, scale: f64| {
        let mut v = Vec::with_capacity(r * m);
        for i in 0..r {
            for j in 0..m {
                v.push(scale * k[(i, j)]);
            }
        }
        v
    };
    let mut gains = flat(&law.ld1, 1.0);
    gains.extend(flat(&law.k1, 1.0));
    if let Some(kd) = &law.kd {
        gains.extend(flat(kd, 1.0 / op.dt()));
    }
    let is_sup = |n: &Norm| matches!(n, Norm::Sup) || matches!(n, Norm::Lp(p) if p.is_infinite());
    let sup_idx = s.recorded_norms.iter().position(is_sup);
    let tol_idx = s
        .recorded_norms
        .iter()
        .position(|n| *n == s.tolerance_norm || (is_sup(n) && is_sup(&s.tolerance_norm)));
    JobState {
        gauss: Gaussian::new(job.seed),
        outcome,
        ratio_idx,
        ratios,
        ratio_bounds,
        gains,
        sup_idx,
        tol_idx,
    }
}
