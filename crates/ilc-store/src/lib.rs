//! ilc-store: the Parquet results folder of an ilc-sweep study.
//!
//! One Arrow schema per table (`jobs`, `curves`, `signals`, see [`schema`]), filled from plain records
//! ([`JobRow`], [`CurveRows`], [`SignalRows`], pushed together as a [`JobRecord`]). The
//! [`ResultsWriter`] streams them into zstd-compressed part files with bounded row groups; a manifest
//! replaced atomically is the single commit point, so a crash loses at most the work since the last
//! [`ResultsWriter::commit`] and never exposes or re-reads uncommitted data. Re-opening a folder resumes it
//! (committed job keys are returned so the engine skips them); [`OpenMode::Fresh`] starts over, but only
//! in a folder that is recognisably an ilc-sweep results folder. A lock file keeps two runs from writing
//! one folder. [`ResultsReader`] and [`compact`] serve the tools that read or tidy results.
//!
//! Layout (see [`layout`]): `DIR/{jobs,curves,signals}/part-NNNNNN.parquet`, plus `DIR/_manifest/` and
//! `DIR/_lock`; bookkeeping names start with `_` or `.`, so `read_parquet('DIR/jobs/*.parquet')` in DuckDB,
//! `pl.read_parquet` and `pyarrow.dataset` see exactly the committed rows.
//!
//! ```
//! use ilc_store::{
//!     CurveRows, JobRecord, JobRow, NormSet, OpenMode, ResultsReader, ResultsSpec, ResultsWriter,
//!     SignalLayout, WriterOptions,
//! };
//!
//! # fn main() -> Result<(), ilc_store::StoreError> {
//! let dir = tempfile::tempdir().unwrap();
//! let out = dir.path().join("results");
//! let spec = ResultsSpec {
//!     study_text: "name = \"demo\"\n".into(),
//!     study_hash: "0123abcd".into(),
//!     tool_version: "0.1.0".into(),
//!     norms: NormSet::new(["l2", "linf"])?,
//!     signals: SignalLayout::SISO,
//! };
//!
//! // A run: push finished jobs, commit (the engine does so every few seconds), finish.
//! let (mut writer, report) = ResultsWriter::open(&out, spec.clone(), OpenMode::Resume, WriterOptions::default())?;
//! assert!(report.created);
//! for key in [7u128, 3, 5] {
//!     let mut curve = CurveRows::new(key);
//!     curve.push_trial(&[1.0, 2.0]);
//!     curve.push_trial(&[0.5, 0.9]);
//!     let job = JobRow {
//!         job_key: key,
//!         study: "demo".into(),
//!         law: "p-type".into(),
//!         lp1: Some(0.5),
//!         trials_run: 2,
//!         termination: "max_trials".into(),
//!         final_err: vec![Some(0.5), Some(0.9)],
//!         best_err: vec![Some(0.5), Some(0.9)],
//!         ..JobRow::default()
//!     };
//!     writer.push(JobRecord { job, curve: Some(curve), signals: vec![] })?;
//! }
//! writer.commit()?;
//! writer.finish()?;
//!
//! // Resuming the same study returns the committed keys, so those jobs are skipped.
//! let (writer, report) = ResultsWriter::open(&out, spec, OpenMode::Resume, WriterOptions::default())?;
//! assert_eq!(report.resumed_jobs, 3);
//! assert!(writer.is_committed(5) && !writer.is_committed(6));
//! drop(writer);
//!
//! // Reading back: rows of a part are sorted by job key, then trial.
//! let reader = ResultsReader::open(&out)?;
//! let keys: Vec<u128> = reader.jobs().map(|r| r.map(|j| j.job_key)).collect::<Result<_, _>>()?;
//! assert_eq!(keys, [3, 5, 7]);
//! assert_eq!(reader.summary()?.curve_rows, 6);
//! # Ok(())
//! # }
//! ```

mod batch_thread;
mod column_stats;
mod decode;
mod encode;
pub mod error;
mod folder;
pub mod key;
pub mod layout;
pub mod lock;
pub mod manifest;
mod merge;
pub mod part;
pub mod reader;
pub mod record;
mod rows;
pub mod schema;
mod sink;
pub mod writer;

pub use error::{Result, StoreError};
pub use folder::Recovery;
pub use key::{job_key_hex, parse_job_key_hex, JobKey};
pub use layout::{parse_shard_writer_id, shard_writer_id, MAIN_WRITER};
pub use lock::{FolderLock, LockInfo};
pub use manifest::{read_live_manifests, read_manifest, Absorbed, Manifest, PartEntry};
pub use part::PartFormat;
pub use reader::{compact, recover_all, CompactReport, ResultsReader, Summary, TableRows};
pub use record::{CurveRows, JobRecord, JobRow, SignalRows};
pub use schema::{
    curves_schema, jobs_schema, lambda_norm_name, lp_norm_name, signals_schema, NormSet,
    SignalLayout, Table, TableSchemas, SCHEMA_VERSION,
};
pub use writer::{CommitReport, OpenMode, OpenReport, ResultsSpec, ResultsWriter, WriterOptions};
