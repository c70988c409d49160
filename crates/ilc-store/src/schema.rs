//! The three table schemas (`jobs`, `curves`, `signals`), each defined exactly once here. The per-study parts
//! of a schema (which error norms are recorded, how many signal channels) are inputs, so a study's schema is
//! built once from its [`NormSet`] and [`SignalLayout`].

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};

use crate::error::{Result, StoreError};

/// Version of the on-disk table layout. Bumped whenever a column is added, removed, renamed or retyped.
pub const SCHEMA_VERSION: u32 = 1;

/// The three tables of a results folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Table {
    /// One row per job.
    Jobs,
    /// One row per (job, trial): error norms of each trial.
    Curves,
    /// One row per (job, trial, sample), for jobs that record signals.
    Signals,
}

impl Table {
    /// All tables, in the order they are written.
    pub const ALL: [Table; 3] = [Table::Jobs, Table::Curves, Table::Signals];

    /// The table's folder name inside a results folder (also its name in messages and metadata).
    pub fn name(self) -> &'static str {
        match self {
            Table::Jobs => "jobs",
            Table::Curves => "curves",
            Table::Signals => "signals",
        }
    }
}

impl std::fmt::Display for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The error norms a study records, by column suffix (`l1`, `l2`, `linf`, `lp_3_5`, `lambda_0_9`, ...).
/// Their order is the column order and the order of the per-norm values in [`crate::JobRow`] and
/// [`crate::CurveRows`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<String>", into = "Vec<String>")]
pub struct NormSet {
    names: Vec<String>,
}

impl NormSet {
    /// Validate norm suffixes: non-empty, lowercase ASCII letters, digits and `_`, starting with a letter,
    /// at most 48 characters, no duplicates.
    pub fn new<I, S>(names: I) -> Result<Self>
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        let names: Vec<String> = names.into_iter().map(Into::into).collect();
        for (i, name) in names.iter().enumerate() {
            let bad = |reason: &str| StoreError::InvalidNormName {
                name: name.clone(),
                reason: reason.to_string(),
            };
            if name.is_empty() || name.len() > 48 {
                return Err(bad("it must have 1 to 48 characters"));
            }
            if !name.as_bytes()[0].is_ascii_lowercase() {
                return Err(bad("it must start with a lowercase letter"));
            }
            if !name
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
            {
                return Err(bad("only lowercase letters, digits and `_` are allowed"));
            }
            if names[..i].contains(name) {
                return Err(bad("it is listed twice"));
            }
        }
        Ok(Self { names })
    }

    /// The suffixes, in column order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// How many norms are recorded.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True when no norm is recorded (curves then have only `job_key` and `trial`).
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }
}

impl TryFrom<Vec<String>> for NormSet {
    type Error = StoreError;
    fn try_from(names: Vec<String>) -> Result<Self> {
        NormSet::new(names)
    }
}

impl From<NormSet> for Vec<String> {
    fn from(set: NormSet) -> Self {
        set.names
    }
}

/// Text of a number inside a column name: shortest decimal form with `.` → `_` and `-` → `m`
/// (3.5 → `3_5`, 0.001 → `0_001`).
fn number_suffix(x: f64) -> String {
    format!("{x}").replace('.', "_").replace('-', "m")
}

/// The column suffix of the Lp norm: `l1`, `l2`, `linf` for p = 1, 2, ∞, else `lp_<p>` (3.5 → `lp_3_5`).
pub fn lp_norm_name(p: f64) -> String {
    if p.is_infinite() {
        "linf".to_string()
    } else if p == 1.0 || p == 2.0 {
        format!("l{p}")
    } else {
        format!("lp_{}", number_suffix(p))
    }
}

/// The column suffix of the λ-norm (exponentially time-weighted sup norm): `lambda_<λ>` (0.9 → `lambda_0_9`).
pub fn lambda_norm_name(lambda: f64) -> String {
    format!("lambda_{}", number_suffix(lambda))
}

/// Channel counts of the `signals` table: outputs (for `yd`, `y`, `e`) and inputs (for `u`). A count of 1
/// gives a plain column (`y`); more give one column per channel (`y_0`, `y_1`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignalLayout {
    /// Number of output channels (columns of `yd`, `y` and `e`).
    pub outputs: usize,
    /// Number of input channels (columns of `u`).
    pub inputs: usize,
}

impl SignalLayout {
    /// One input, one output.
    pub const SISO: SignalLayout = SignalLayout {
        outputs: 1,
        inputs: 1,
    };

    /// Column names of one signal (`y` or `y_0`, `y_1`, ...) for `channels` channels.
    pub fn channel_columns(signal: &str, channels: usize) -> Vec<String> {
        if channels == 1 {
            vec![signal.to_string()]
        } else {
            (0..channels).map(|c| format!("{signal}_{c}")).collect()
        }
    }
}

impl Default for SignalLayout {
    fn default() -> Self {
        Self::SISO
    }
}

/// Arrow type used for low-cardinality text columns (`study`, `plant`, `reference`, `law`, `termination`,
/// `kernel`): dictionary-encoded in memory and in the file; pandas reads it as `category`, Polars as
/// `Categorical`, DuckDB as `VARCHAR`.
pub fn dictionary_text() -> DataType {
    DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8))
}

fn f64_col(name: &str, nullable: bool) -> Field {
    Field::new(name, DataType::Float64, nullable)
}

fn i64_col(name: &str, nullable: bool) -> Field {
    Field::new(name, DataType::Int64, nullable)
}

/// Gain columns of the `jobs` table, in order; a law that lacks a gain writes null.
pub const GAIN_COLUMNS: [&str; 6] = ["lp1", "ld1", "lp2", "ld2", "lp", "ld"];

/// Bound columns of the `jobs` table (nullable f64), in order.
pub const BOUND_COLUMNS: [&str; 7] = [
    "rho_minus",
    "rho_1",
    "rho_2",
    "rho_bar",
    "rho_bar_paper",
    "rho_p_type",
    "spectral_radius",
];

/// Name of the `jobs` column holding the final (last trial's) error in `norm`.
pub fn final_err_column(norm: &str) -> String {
    format!("final_err_{norm}")
}

/// Name of the `jobs` column holding the best (smallest over trials) error in `norm`.
pub fn best_err_column(norm: &str) -> String {
    format!("best_err_{norm}")
}

/// Name of the `curves` column holding the error in `norm`.
pub fn curve_err_column(norm: &str) -> String {
    format!("err_{norm}")
}

/// The `jobs` schema for a study recording `norms`.
pub fn jobs_schema(norms: &NormSet) -> Schema {
    let mut fields = vec![
        Field::new("job_key", DataType::Utf8, false),
        Field::new("study", dictionary_text(), false),
        Field::new("plant", dictionary_text(), false),
        Field::new("reference", dictionary_text(), false),
        Field::new("law", dictionary_text(), false),
    ];
    fields.extend(GAIN_COLUMNS.iter().map(|g| f64_col(g, true)));
    fields.extend([
        f64_col("dt", false),
        i64_col("n_samples", false),
        i64_col("lead", false),
        i64_col("replicate", false),
        Field::new("seed", DataType::UInt64, false),
    ]);
    fields.extend(BOUND_COLUMNS.iter().map(|b| f64_col(b, true)));
    fields.extend([
        Field::new("theorem_holds", DataType::Boolean, true),
        i64_col("trials_run", false),
        Field::new("converged", DataType::Boolean, false),
        i64_col("trials_to_tol", true),
        Field::new("diverged", DataType::Boolean, false),
        Field::new("termination", dictionary_text(), false),
    ]);
    fields.extend(
        norms
            .names()
            .iter()
            .map(|n| f64_col(&final_err_column(n), true)),
    );
    fields.extend(
        norms
            .names()
            .iter()
            .map(|n| f64_col(&best_err_column(n), true)),
    );
    fields.extend([
        f64_col("max_ratio", true),
        i64_col("violations", true),
        i64_col("violations_paper", true),
        Field::new("kernel", dictionary_text(), true),
        i64_col("wall_us", false),
        Field::new("error", DataType::Utf8, true),
    ]);
    Schema::new(fields)
}

/// The `curves` schema for a study recording `norms`: `job_key`, `trial` (1 = the initial input's trial),
/// then `err_<norm>` per norm.
pub fn curves_schema(norms: &NormSet) -> Schema {
    let mut fields = vec![
        Field::new("job_key", DataType::Utf8, false),
        i64_col("trial", false),
    ];
    fields.extend(
        norms
            .names()
            .iter()
            .map(|n| f64_col(&curve_err_column(n), false)),
    );
    Schema::new(fields)
}

/// The `signals` schema: `job_key`, `trial`, `t`, then `yd`, `y`, `u`, `e` (one column per channel each).
pub fn signals_schema(layout: SignalLayout) -> Schema {
    let mut fields = vec![
        Field::new("job_key", DataType::Utf8, false),
        i64_col("trial", false),
        f64_col("t", false),
    ];
    for (signal, channels) in [
        ("yd", layout.outputs),
        ("y", layout.outputs),
        ("u", layout.inputs),
        ("e", layout.outputs),
    ] {
        fields.extend(
            SignalLayout::channel_columns(signal, channels)
                .iter()
                .map(|c| f64_col(c, false)),
        );
    }
    Schema::new(fields)
}

/// A study's three schemas, built once and shared by the writer, the reader and compaction.
#[derive(Debug, Clone)]
pub struct TableSchemas {
    /// Recorded norms (per-norm columns of `jobs` and `curves`).
    pub norms: NormSet,
    /// Signal channels (columns of `signals`).
    pub layout: SignalLayout,
    /// The `jobs` schema.
    pub jobs: SchemaRef,
    /// The `curves` schema.
    pub curves: SchemaRef,
    /// The `signals` schema.
    pub signals: SchemaRef,
    /// The schema of the batches the `curves` encoder builds: [`TableSchemas::curves`] with
    /// `job_key` as a dictionary (see [`batch_schema`]).
    curves_batch: SchemaRef,
    /// The same for `signals`.
    signals_batch: SchemaRef,
}

/// `schema` with its `job_key` column (the first) as an Int32-keyed dictionary of strings: the
/// type of the batches the `curves` and `signals` encoders build, whose rows repeat each job's
/// key (one row per trial or sample). The Parquet writer resolves the dictionary against the
/// file's own schema (`job_key` Utf8), so the files, and what readers get back, are those of
/// plain strings, byte for byte (tested in `encode.rs`); the writer just hashes each distinct key
/// once instead of once per row, and the batch holds 4 bytes per row instead of 36.
fn batch_schema(schema: &Schema) -> Schema {
    let fields = schema.fields().iter().map(|f| {
        if f.name() == "job_key" {
            Arc::new(f.as_ref().clone().with_data_type(DataType::Dictionary(
                Box::new(DataType::Int32),
                Box::new(DataType::Utf8),
            )))
        } else {
            f.clone()
        }
    });
    Schema::new_with_metadata(fields.collect::<Vec<_>>(), schema.metadata().clone())
}

impl TableSchemas {
    /// Build all three schemas for a study.
    pub fn new(norms: NormSet, layout: SignalLayout) -> Self {
        let jobs = Arc::new(jobs_schema(&norms));
        let curves = Arc::new(curves_schema(&norms));
        let signals = Arc::new(signals_schema(layout));
        Self {
            norms,
            layout,
            jobs,
            curves_batch: Arc::new(batch_schema(&curves)),
            signals_batch: Arc::new(batch_schema(&signals)),
            curves,
            signals,
        }
    }

    /// The schema of the batches the encoder builds for `table`: the table's schema, but for
    /// `curves` and `signals` with a dictionary `job_key` ([`batch_schema`]).
    pub(crate) fn batch(&self, table: Table) -> &SchemaRef {
        match table {
            Table::Jobs => &self.jobs,
            Table::Curves => &self.curves_batch,
            Table::Signals => &self.signals_batch,
        }
    }

    /// The schema of `table`.
    pub fn get(&self, table: Table) -> &SchemaRef {
        match table {
            Table::Jobs => &self.jobs,
            Table::Curves => &self.curves,
            Table::Signals => &self.signals,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn norm_names_follow_the_documented_pattern() {
        assert_eq!(lp_norm_name(1.0), "l1");
        assert_eq!(lp_norm_name(2.0), "l2");
        assert_eq!(lp_norm_name(f64::INFINITY), "linf");
        assert_eq!(lp_norm_name(3.5), "lp_3_5");
        assert_eq!(lp_norm_name(3.0), "lp_3");
        assert_eq!(lambda_norm_name(0.9), "lambda_0_9");
        assert_eq!(lambda_norm_name(0.001), "lambda_0_001");
        let all = [
            lp_norm_name(1.0),
            lp_norm_name(3.5),
            lambda_norm_name(0.9),
            lp_norm_name(f64::INFINITY),
        ];
        NormSet::new(all).expect("generated names are valid");
    }

    #[test]
    fn norm_set_rejects_unusable_names() {
        for bad in ["", "L2", "2l", "l 2", "l-2", "l2;drop"] {
            assert!(NormSet::new([bad]).is_err(), "{bad:?} accepted");
        }
        let err = NormSet::new(["l2", "l2"]).unwrap_err().to_string();
        assert!(err.contains("twice"), "{err}");
    }

    #[test]
    fn jobs_columns_are_the_documented_ones() {
        let norms = NormSet::new(["l2", "linf"]).unwrap();
        let schema = jobs_schema(&norms);
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        let expected = [
            "job_key",
            "study",
            "plant",
            "reference",
            "law",
            "lp1",
            "ld1",
            "lp2",
            "ld2",
            "lp",
            "ld",
            "dt",
            "n_samples",
            "lead",
            "replicate",
            "seed",
            "rho_minus",
            "rho_1",
            "rho_2",
            "rho_bar",
            "rho_bar_paper",
            "rho_p_type",
            "spectral_radius",
            "theorem_holds",
            "trials_run",
            "converged",
            "trials_to_tol",
            "diverged",
            "termination",
            "final_err_l2",
            "final_err_linf",
            "best_err_l2",
            "best_err_linf",
            "max_ratio",
            "violations",
            "violations_paper",
            "kernel",
            "wall_us",
            "error",
        ];
        assert_eq!(names, expected);
        assert_eq!(
            schema.field_with_name("law").unwrap().data_type(),
            &dictionary_text()
        );
        assert!(schema
            .field_with_name("trials_to_tol")
            .unwrap()
            .is_nullable());
        assert!(!schema.field_with_name("trials_run").unwrap().is_nullable());
    }

    #[test]
    fn curves_and_signals_columns() {
        let norms = NormSet::new(["l1", "lp_3_5"]).unwrap();
        let names = |s: Schema| {
            s.fields()
                .iter()
                .map(|f| f.name().clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(
            names(curves_schema(&norms)),
            ["job_key", "trial", "err_l1", "err_lp_3_5"]
        );
        assert_eq!(
            names(signals_schema(SignalLayout::SISO)),
            ["job_key", "trial", "t", "yd", "y", "u", "e"]
        );
        assert_eq!(
            names(signals_schema(SignalLayout {
                outputs: 2,
                inputs: 1
            })),
            ["job_key", "trial", "t", "yd_0", "yd_1", "y_0", "y_1", "u", "e_0", "e_1"]
        );
    }
}
