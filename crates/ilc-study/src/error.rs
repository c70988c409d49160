//! Typed errors of this crate. Every study problem is a [`Diagnostic`] naming the field path
//! and, where the toml parser knows it, the line and column.

use std::fmt;
use std::path::PathBuf;

use crate::path::FieldPath;

/// One problem found in a study file.
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostic {
    /// Where the problem is (`laws[1].gains.lp1`); `None` for whole-file problems (syntax).
    pub path: Option<FieldPath>,
    /// 1-based line and column, when known.
    pub position: Option<(usize, usize)>,
    /// What is wrong and what was expected.
    pub message: String,
    /// For a problem inside a string value (a constraint): the 1-based character in the
    /// string, so the position can point at it rather than at the opening quote.
    pub(crate) char_in_value: Option<usize>,
}

impl Diagnostic {
    /// A diagnostic at a field path (the position is filled in later from the source map).
    pub fn at(path: &FieldPath, message: impl Into<String>) -> Self {
        Self {
            path: Some(path.clone()),
            position: None,
            message: message.into(),
            char_in_value: None,
        }
    }
}

/// Why a study could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// The study file itself could not be read.
    #[error("{}: cannot read the study file: {source}", file.display())]
    Read {
        /// The study file.
        file: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The study file was read but is not a valid study.
    #[error("{}", format_diagnostics(file, diagnostics))]
    Invalid {
        /// The study file.
        file: PathBuf,
        /// Every problem found (at least one), in file order where positions are known.
        diagnostics: Vec<Diagnostic>,
    },
}

impl StudyError {
    /// The diagnostics of an invalid study (empty for a read error).
    pub fn diagnostics(&self) -> &[Diagnostic] {
        match self {
            StudyError::Read { .. } => &[],
            StudyError::Invalid { diagnostics, .. } => diagnostics,
        }
    }
}

fn format_diagnostics(file: &std::path::Path, diags: &[Diagnostic]) -> String {
    let mut out = String::new();
    for (i, d) in diags.iter().enumerate() {
        if i > 0 {
            out.push('\n');
        }
        out.push_str(&format!("{}", DiagnosticLine { file, diag: d }));
    }
    out
}

/// `file:line:col: field.path: message`.
struct DiagnosticLine<'a> {
    file: &'a std::path::Path,
    diag: &'a Diagnostic,
}

impl fmt::Display for DiagnosticLine<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some((l, c)) = self.diag.position {
            write!(f, ":{l}:{c}")?;
        }
        match &self.diag.path {
            Some(p) => write!(f, ": {p}: {}", self.diag.message),
            None => write!(f, ": {}", self.diag.message),
        }
    }
}

/// A `--shard` value that is malformed or cannot be resolved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShardError {
    /// Not of the form `i/n` or `auto`.
    #[error("invalid shard `{given}`: expected `i/n` (0 <= i < n, e.g. `0/4`) or `auto`")]
    Syntax {
        /// The text given.
        given: String,
    },
    /// `n` is zero.
    #[error("invalid shard `{given}`: the shard count must be at least 1")]
    ZeroCount {
        /// The text given.
        given: String,
    },
    /// `i >= n`.
    #[error("invalid shard `{given}`: shard index {index} must be less than the count {count} (shards are numbered 0..{count})")]
    IndexOutOfRange {
        /// The text given.
        given: String,
        /// The index.
        index: u64,
        /// The count.
        count: u64,
    },
    /// `--shard auto` outside a Slurm job array.
    #[error("--shard auto needs a Slurm job array, but {missing} is not set; run inside `sbatch --array=...` or give --shard i/n")]
    NotInSlurmArray {
        /// The variable that is missing.
        missing: &'static str,
    },
    /// A Slurm variable is set but unusable.
    #[error("--shard auto: {variable}={value:?} {problem}; give --shard i/n instead")]
    BadSlurmVariable {
        /// The variable.
        variable: &'static str,
        /// Its value.
        value: String,
        /// What is wrong with it.
        problem: String,
    },
}

/// A job count that does not fit in 64 bits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("the study has more than 2^64 jobs ({what} overflows); reduce the grids")]
pub struct CountOverflow {
    /// Which product overflowed.
    pub what: String,
}

/// A reference that cannot be sampled on a given time grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    /// A loaded signal has a different number of samples than the grid.
    #[error("{source_file} has {rows} samples but the time grid has {n_samples} (dt = {dt}, N = round(T/dt) + 1); regenerate the file for this grid or change the sampling")]
    Length {
        /// The data file.
        source_file: String,
        /// Rows in the file.
        rows: usize,
        /// Samples of the grid.
        n_samples: usize,
        /// The grid step.
        dt: f64,
    },
    /// The file's time column disagrees with t_i = i*dt.
    #[error("{source_file}: time column has t = {found} in row {row} but the grid has t_{row} = {expected} (dt = {dt})")]
    TimeColumn {
        /// The data file.
        source_file: String,
        /// The 0-based data row.
        row: usize,
        /// The time in the file.
        found: f64,
        /// The time on the grid.
        expected: f64,
        /// The grid step.
        dt: f64,
    },
    /// The reference drives an output the plant lacks, or has more channels than it has outputs.
    #[error("the reference needs {needed} output(s) but the plant has {outputs}")]
    Outputs {
        /// Outputs the reference needs.
        needed: usize,
        /// Outputs of the plant.
        outputs: usize,
    },
}
