//! Run settings, perturbations, output and kernel choice of a study.

use std::fmt;
use std::path::PathBuf;

/// A norm exponent p in [1, inf].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PNorm {
    /// 1 <= p < inf.
    P(f64),
    /// The sup norm (p = inf).
    Inf,
}

impl PNorm {
    /// p as a float (`f64::INFINITY` for the sup norm).
    pub fn p(self) -> f64 {
        match self {
            PNorm::P(p) => p,
            PNorm::Inf => f64::INFINITY,
        }
    }
}

impl fmt::Display for PNorm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PNorm::P(p) => write!(f, "{p}"),
            PNorm::Inf => f.write_str("inf"),
        }
    }
}

/// What e_0 is for the first update (there is no previous trial yet).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum E0Convention {
    /// e_0 := e_1 (ilc-math.md's default: no previous difference).
    E1,
    /// e_0 := 0.
    Zero,
}

/// The lead (shift) applied to the stored-trial learning terms.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lead {
    /// The plant's relative degree, found by the engine per plant.
    Auto,
    /// A fixed number of samples.
    Samples(u32),
}

/// The input of trial 1.
#[derive(Clone, Debug, PartialEq)]
pub enum InitialInput {
    /// The same constant on every input channel and sample.
    Constant(f64),
    /// One constant per input channel (length = plant inputs).
    PerInput(Vec<f64>),
}

/// `[run]`: how each job's trials run and stop.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSettings {
    /// Trials at most (trial 1 runs the initial input).
    pub max_trials: u32,
    /// Error level that counts as converged, measured in `tolerance_norm`.
    pub tolerance: f64,
    /// The norm the tolerance applies to.
    pub tolerance_norm: PNorm,
    /// A job has diverged when its error's sup norm (largest sample) exceeds this, or an error
    /// or input sample is not finite; whatever `tolerance_norm` is.
    pub divergence: f64,
    /// p values whose error norms are recorded for every trial.
    pub norms: Vec<PNorm>,
    /// lambda values whose lambda norms are recorded for every trial.
    pub lambdas: Vec<f64>,
    /// The e_0 convention.
    pub e0: E0Convention,
    /// The lead.
    pub lead: Lead,
    /// The initial input u_1.
    pub initial_input: InitialInput,
    /// Stop a job at the first trial whose error is below the tolerance.
    pub stop_on_tolerance: bool,
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            max_trials: 50,
            tolerance: 1e-6,
            tolerance_norm: PNorm::Inf,
            divergence: 1e10,
            norms: vec![PNorm::P(1.0), PNorm::P(2.0), PNorm::Inf],
            lambdas: Vec::new(),
            e0: E0Convention::E1,
            lead: Lead::Auto,
            initial_input: InitialInput::Constant(0.0),
            stop_on_tolerance: false,
        }
    }
}

/// `[perturbation]`: random initial-state error and measurement noise, and replicates.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Perturbation {
    /// Standard deviation of each initial-state component's error, drawn afresh every trial.
    pub x0_sigma: f64,
    /// Standard deviation of the noise added to every measured output sample.
    pub noise_sigma: f64,
    /// Replicates of every point (>= 1).
    pub replicates: u32,
    /// The seed of the draws (the perturbation's own, else the study's); `None` when nothing
    /// is random.
    pub seed: Option<u64>,
}

impl Perturbation {
    /// True when any perturbation is random.
    pub fn is_active(&self) -> bool {
        self.x0_sigma > 0.0 || self.noise_sigma > 0.0
    }
}

/// What a run records.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Record {
    /// One summary row per job.
    Summary,
    /// Summary plus the error norms of every trial.
    Curves,
    /// Curves plus the full signals of the `signal_trials`.
    Signals,
}

/// `[output]`.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputSettings {
    /// Output folder (default `results/<study name>`), relative to the working directory.
    pub dir: PathBuf,
    /// What is recorded.
    pub record: Record,
    /// 1-based trials whose full signals are written (only with `Record::Signals`).
    pub signal_trials: Vec<u32>,
}

/// Which trial kernel the engine uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Let the engine choose per batch.
    Auto,
    /// Dense lifted (the reference kernel).
    Dense,
    /// State-space recursion.
    StateSpace,
    /// FFT-based Toeplitz products.
    Fft,
}
