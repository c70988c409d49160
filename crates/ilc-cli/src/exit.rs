//! Exit codes of `ilc-sweep`, defined in one place. Every subcommand returns an [`Exit`] on
//! success paths and an error otherwise; [`classify`] maps errors to codes by their type.
//!
//! | code | meaning |
//! |---|---|
//! | 0  | success (for `check`: every study is valid) |
//! | 2  | bad input: invalid study file, unreadable study, bad command line or `--shard` value, a wrong or mismatched results folder (a file, another schema version), a study that plans one job twice (found while running) |
//! | 3  | interrupted (Ctrl-C / SIGTERM): the run stopped after committing the jobs already finished; rerunning resumes |
//! | 4  | the run finished, but some jobs could not be run (their rows say why); diverging or ill-posed jobs are results, not failures, and exit 0 |
//! | 5  | `collect`: the results are incomplete (missing, duplicated or foreign jobs); the `sbatch --array=...` lines to rerun are printed |
//! | 74 | I/O error on the output (disk full, permission, output folder locked by another run), or a damaged results folder (unparsable or self-contradictory manifest, truncated or missing part file) |
//! | 70 | internal error (a bug: please report it) |

use std::process::ExitCode;

use ilc_engine::EngineError;
use ilc_slurm::SlurmError;
use ilc_store::StoreError;
use ilc_study::{CountOverflow, ShardError, StudyError};

/// A documented exit status.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Exit {
    /// 0: success.
    Ok = 0,
    /// 2: bad study file or command line.
    BadInput = 2,
    /// 3: interrupted; what was finished is committed.
    Interrupted = 3,
    /// 4: some jobs could not be run.
    JobFailures = 4,
    /// 5: `collect` found the results incomplete.
    Incomplete = 5,
    /// 70: internal error.
    Internal = 70,
    /// 74: I/O error on the output.
    Io = 74,
}

impl From<Exit> for ExitCode {
    fn from(e: Exit) -> Self {
        ExitCode::from(e as u8)
    }
}

/// An error type that is only its message, for the classes [`classify`] tells apart by type.
macro_rules! message_error {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug)]
        pub struct $name(pub String);

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl std::error::Error for $name {}
    };
}

message_error!(
    /// A command-line usage problem found after clap parsing (e.g. conflicting options).
    UsageError
);

message_error!(
    /// A study that plans the same job (the same key) more than once, found while running it: grids
    /// too large for `check` to enumerate (a random draw of more than 1,000,000 values, a plant family
    /// beyond the duplicate check) can repeat a point. A defect of the study file, so exit 2.
    RepeatedJobs
);

/// Maps an error to its exit code by the types in its chain.
pub fn classify(err: &anyhow::Error) -> Exit {
    for cause in err.chain() {
        if cause.is::<StudyError>()
            || cause.is::<ShardError>()
            || cause.is::<UsageError>()
            || cause.is::<RepeatedJobs>()
            || cause.is::<CountOverflow>()
        {
            return Exit::BadInput;
        }
        if let Some(e) = cause.downcast_ref::<StoreError>() {
            return match e {
                // The user pointed at the wrong folder or changed the study: fixable by the user.
                StoreError::NotAResultsFolder { .. }
                | StoreError::NoResults { .. }
                | StoreError::StudyMismatch { .. }
                | StoreError::SchemaVersion { .. }
                | StoreError::SpecMismatch { .. }
                | StoreError::WritersDisagree { .. }
                | StoreError::FreshNeedsMainWriter { .. }
                | StoreError::BadWriterId { .. }
                | StoreError::InvalidNormName { .. }
                | StoreError::NotAFolder { .. } => Exit::BadInput,
                StoreError::Internal { .. } => Exit::Internal,
                _ => Exit::Io,
            };
        }
        if let Some(e) = cause.downcast_ref::<SlurmError>() {
            return match e {
                SlurmError::Io { .. }
                | SlurmError::Scontrol { .. }
                | SlurmError::Squeue { .. }
                | SlurmError::BadSqueueLine { .. } => Exit::Io,
                SlurmError::ShardOutOfRange { .. } | SlurmError::DuplicatePlannedKey { .. } => {
                    Exit::Internal
                }
                _ => Exit::BadInput,
            };
        }
        if let Some(e) = cause.downcast_ref::<EngineError>() {
            return match e {
                EngineError::KernelUnavailable(_) => Exit::BadInput,
                EngineError::ThreadPool { .. } => Exit::Internal,
            };
        }
        if cause.is::<std::io::Error>() {
            return Exit::Io;
        }
    }
    Exit::Internal
}
