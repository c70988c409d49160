//! Typed errors of the numeric core.
//!
//! Every variant names the object at fault (matrix, gain, setting) and the
//! offending shape or value, so the study layer can attach a file and field path.

use thiserror::Error;

/// Everything that can go wrong when building plants, operators, laws or jobs.
///
/// The variants carry plain data (names, shapes, values) so the error is `Clone`
/// and comparable, and can be stored inside a [`crate::Termination`].
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CoreError {
    /// A matrix that must be square is not (e.g. `A`).
    #[error("matrix {matrix} must be square, but is {rows}x{cols}")]
    NotSquare {
        /// Name of the matrix (`"A"`, `"K2"`, ...).
        matrix: &'static str,
        /// Rows found.
        rows: usize,
        /// Columns found.
        cols: usize,
    },
    /// A matrix has the wrong shape relative to the others.
    #[error("matrix {matrix} is {rows}x{cols}, expected {expected_rows}x{expected_cols} ({why})")]
    ShapeMismatch {
        /// Name of the matrix at fault.
        matrix: &'static str,
        /// Rows found.
        rows: usize,
        /// Columns found.
        cols: usize,
        /// Rows expected.
        expected_rows: usize,
        /// Columns expected.
        expected_cols: usize,
        /// Which dimension rule was broken, e.g. "rows of B must equal rows of A".
        why: &'static str,
    },
    /// Row-major input data whose rows do not all have the same length.
    #[error("matrix {matrix}: row {row} has {len} entries, but row 0 has {expected}")]
    RaggedRows {
        /// Name of the matrix.
        matrix: &'static str,
        /// Index of the first offending row.
        row: usize,
        /// Its length.
        len: usize,
        /// Length of row 0.
        expected: usize,
    },
    /// A NaN or infinite entry.
    #[error("matrix {matrix} has a non-finite entry {value} at ({row}, {col})")]
    NonFinite {
        /// Name of the matrix or signal.
        matrix: &'static str,
        /// Row of the entry.
        row: usize,
        /// Column of the entry.
        col: usize,
        /// The value found.
        value: f64,
    },
    /// A transfer function whose numerator degree exceeds its denominator degree.
    #[error("transfer function is improper: numerator degree {num_degree} > denominator degree {den_degree}; an ILC plant needs deg num <= deg den")]
    ImproperTransferFunction {
        /// Degree of the numerator (after stripping leading zeros).
        num_degree: usize,
        /// Degree of the denominator (after stripping leading zeros).
        den_degree: usize,
    },
    /// A transfer function polynomial that is empty or identically zero.
    #[error("transfer function {which} polynomial is empty or all zero")]
    ZeroPolynomial {
        /// `"numerator"` or `"denominator"`.
        which: &'static str,
    },
    /// A non-finite transfer-function coefficient.
    #[error("transfer function {which} coefficient {index} is not finite ({value})")]
    NonFiniteCoefficient {
        /// `"numerator"` or `"denominator"`.
        which: &'static str,
        /// Index in the coefficient vector (descending powers).
        index: usize,
        /// The value found.
        value: f64,
    },
    /// A sampling step that is not a positive finite number.
    #[error("sampling step dt must be positive and finite, got {dt}")]
    InvalidDt {
        /// The value found.
        dt: f64,
    },
    /// A horizon that is not a non-negative whole number of sampling steps.
    #[error("horizon T = {horizon} is not a whole number of steps dt = {dt} (T/dt = {ratio}); choose T as a multiple of dt")]
    HorizonNotMultiple {
        /// Horizon T.
        horizon: f64,
        /// Step dt.
        dt: f64,
        /// T / dt.
        ratio: f64,
    },
    /// A horizon that is negative or non-finite.
    #[error("horizon T must be finite and >= 0, got {horizon}")]
    InvalidHorizon {
        /// The value found.
        horizon: f64,
    },
    /// Fewer samples than the operator needs (N must be at least lead + 1).
    #[error("horizon of {n_samples} samples is too short for lead {lead}: need at least lead + 1 samples")]
    HorizonTooShort {
        /// Number of samples.
        n_samples: usize,
        /// Lead (relative degree) in use.
        lead: usize,
    },
    /// Stacked Markov parameters that are not a whole number of m x r blocks, or fewer blocks
    /// than the horizon needs.
    #[error(
        "Markov parameters of {rows}x{cols} are not at least {n_samples} blocks of {outputs} \
         output row(s) each: a trial of N samples needs h_0..h_(N-1)"
    )]
    MarkovShape {
        /// Rows given.
        rows: usize,
        /// Columns given (inputs r).
        cols: usize,
        /// Outputs m (rows per block).
        outputs: usize,
        /// Samples N the operator needs.
        n_samples: usize,
    },
    /// All Markov parameters on the horizon vanish: the input cannot influence the output.
    #[error("all Markov parameters h_0..h_{} are zero (relative to tolerance): the input does not reach the output on this horizon", .n_samples.saturating_sub(1))]
    NoInputOutputCoupling {
        /// Number of samples inspected.
        n_samples: usize,
    },
    /// `I + D K2` is singular (or numerically so): the current-trial feedback loop is ill-posed.
    #[error("I + D K2 is singular (loop sensitivity {condition:e}): the algebraic loop of current-trial feedback is ill-posed; change Lp2/Ld2")]
    SingularFeedthrough {
        /// ||(I + D K2)^-1|| (1 + ||D K2||) (infinite when exactly singular).
        condition: f64,
    },
    /// A gain matrix of the wrong shape (gains are r x m).
    #[error(
        "gain {gain} is {rows}x{cols}, expected {expected_rows}x{expected_cols} (inputs x outputs)"
    )]
    GainShape {
        /// Gain name (`"Lp1"`, ...).
        gain: &'static str,
        /// Rows found.
        rows: usize,
        /// Columns found.
        cols: usize,
        /// Expected rows (r).
        expected_rows: usize,
        /// Expected columns (m).
        expected_cols: usize,
    },
    /// A scalar gain used where the plant is not square (r != m).
    #[error("gain {gain} is a scalar, but the plant has r = {inputs} inputs and m = {outputs} outputs; give an r x m matrix")]
    ScalarGainNonSquare {
        /// Gain name.
        gain: &'static str,
        /// r.
        inputs: usize,
        /// m.
        outputs: usize,
    },
    /// A non-finite gain.
    #[error("gain {gain} has a non-finite entry {value}")]
    NonFiniteGain {
        /// Gain name.
        gain: &'static str,
        /// The value found.
        value: f64,
    },
    /// A norm parameter outside its domain (p in [1, inf], lambda > 0 finite).
    #[error("norm {what} = {value} is invalid: {why}")]
    InvalidNorm {
        /// `"p"` or `"lambda"`.
        what: &'static str,
        /// The value found.
        value: f64,
        /// What is allowed.
        why: &'static str,
    },
    /// A run setting outside its domain.
    #[error("setting {field} = {value} is invalid: {why}")]
    InvalidSetting {
        /// Field name (`"max_trials"`, ...).
        field: &'static str,
        /// The value found, rendered.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
    /// A job's learning law was built for a different K2 than the operator's.
    #[error("the job's K2 differs from the operator's K2 (max abs difference {max_abs_diff:e}); group jobs by K2 and build one operator per K2")]
    FeedbackGainMismatch {
        /// Largest entrywise difference.
        max_abs_diff: f64,
    },
    /// A numerical routine failed (eigenvalue iteration, non-finite matrix exponential).
    #[error("numerical failure in {routine}: {why}")]
    Numerical {
        /// Routine name.
        routine: &'static str,
        /// What happened.
        why: &'static str,
    },
}
