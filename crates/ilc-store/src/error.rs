//! Typed errors of the results store: every variant names the file or folder at fault and, where there is
//! one, what the user can do about it.

use std::path::PathBuf;

/// Everything that can go wrong while writing, opening, reading or compacting a results folder.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A filesystem operation failed.
    #[error("cannot {op} {}: {source}", path.display())]
    Io {
        /// What was being done (e.g. "create", "rename", "fsync").
        op: &'static str,
        /// The file or folder the operation was applied to.
        path: PathBuf,
        /// The underlying OS error.
        #[source]
        source: std::io::Error,
    },
    /// The Parquet library failed on a file.
    #[error("parquet error in {}: {source}", path.display())]
    Parquet {
        /// The part file being written or read.
        path: PathBuf,
        /// The underlying Parquet error.
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// Arrow refused to build a record batch (an internal inconsistency between schema and rows).
    #[error("arrow error while {context}: {source}")]
    Arrow {
        /// What was being built.
        context: String,
        /// The underlying Arrow error.
        #[source]
        source: arrow_schema::ArrowError,
    },
    /// The folder holds files but is not an ilc-sweep results folder; nothing in it was touched.
    #[error(
        "{} is not an ilc-sweep results folder (it has no _manifest/manifest.json but contains `{entry}`); \
         nothing was written or deleted. Choose an empty or new folder with --out",
        dir.display()
    )]
    NotAResultsFolder {
        /// The folder that was refused.
        dir: PathBuf,
        /// One foreign entry found in it.
        entry: String,
    },
    /// The results path is a file, or lies under a file: it cannot be a results folder.
    #[error(
        "{} is not a folder (it, or a folder above it, is a file); a results folder is a directory: \
         choose another path with --out (or [output] dir)",
        path.display()
    )]
    NotAFolder {
        /// The path given as the results folder.
        path: PathBuf,
    },
    /// A folder opened for reading has no results manifest.
    #[error("{} holds no ilc-sweep results (no _manifest/manifest.json); check the path, or run the study first", dir.display())]
    NoResults {
        /// The folder.
        dir: PathBuf,
    },
    /// The folder holds results of a different study (a different hash of the study text and
    /// the data files it reads).
    #[error(
        "{} holds results of a different study (study hash {existing}, this study is {requested}; \
         the hash covers the study text and the contents of the data files it reads); \
         re-run with --fresh to discard those results, or choose another --out folder",
        dir.display()
    )]
    StudyMismatch {
        /// The results folder.
        dir: PathBuf,
        /// Study hash recorded in the folder's manifest.
        existing: String,
        /// Study hash of the run that tried to open it.
        requested: String,
    },
    /// Same study hash but a different table layout (recorded norms or signal channels): an engine bug or a
    /// hand-edited manifest.
    #[error(
        "{} records {what} = {existing} but this run writes {requested}; re-run with --fresh or choose another --out folder",
        dir.display()
    )]
    SpecMismatch {
        /// The results folder.
        dir: PathBuf,
        /// Which property differs.
        what: &'static str,
        /// Value recorded in the manifest.
        existing: String,
        /// Value requested by this run.
        requested: String,
    },
    /// The folder was written with a results schema version this build does not understand.
    #[error(
        "{} uses results schema version {found}, this build reads version {supported}; \
         use a matching ilc-sweep version or re-run with --fresh",
        dir.display()
    )]
    SchemaVersion {
        /// The results folder.
        dir: PathBuf,
        /// Version found in the manifest.
        found: u32,
        /// Version this build writes and reads.
        supported: u32,
    },
    /// The manifest exists but cannot be parsed.
    #[error(
        "manifest {} is unreadable ({reason}); the folder's results cannot be trusted: \
         re-run with --fresh to start over",
        path.display()
    )]
    CorruptManifest {
        /// The manifest file.
        path: PathBuf,
        /// Why it could not be used.
        reason: String,
    },
    /// A part file that the manifest lists as committed is missing or damaged (not something a crash of
    /// ilc-sweep can cause: the file was removed or modified from outside).
    #[error(
        "committed part file {} is {reason}; it was changed outside ilc-sweep. \
         Restore it, or re-run with --fresh to start over",
        path.display()
    )]
    CommittedPartDamaged {
        /// The part file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A committed part file does not hold the table layout its manifest promises.
    #[error("part file {} does not match the {table} schema: {reason}", path.display())]
    BadPart {
        /// The part file.
        path: PathBuf,
        /// The table it belongs to.
        table: &'static str,
        /// What does not match.
        reason: String,
    },
    /// Another live process holds the folder's lock.
    #[error(
        "{} is locked by a running ilc-sweep (writer `{writer}`, pid {pid} on {hostname}, started {started}); \
         wait for it to finish or stop it, or choose another --out folder",
        dir.display()
    )]
    LockHeld {
        /// The results folder.
        dir: PathBuf,
        /// The writer namespace whose lock is held (`main`, `shard-3-of-8`).
        writer: String,
        /// Process id of the holder.
        pid: u32,
        /// Host of the holder.
        hostname: String,
        /// When the holder started (UTC, RFC 3339-like).
        started: String,
    },
    /// The lock belongs to a process on another host, whose liveness cannot be checked from here.
    #[error(
        "{} is locked by pid {pid} on host {hostname} (started {started}), which cannot be checked from this host; \
         if no ilc-sweep runs there on this folder any more, delete {}",
        dir.display(),
        dir.join(crate::layout::lock_file_name(writer)).display()
    )]
    LockedOnOtherHost {
        /// The results folder.
        dir: PathBuf,
        /// The writer namespace whose lock is held.
        writer: String,
        /// Process id of the holder.
        pid: u32,
        /// Host of the holder.
        hostname: String,
        /// When the holder started.
        started: String,
    },
    /// The lock file exists but cannot be parsed (it was written from outside ilc-sweep).
    #[error("lock file {} is unreadable ({reason}); if no ilc-sweep is running on this folder, delete it", path.display())]
    LockUnreadable {
        /// The lock file.
        path: PathBuf,
        /// Why it could not be parsed.
        reason: String,
    },
    /// A recorded-norm name cannot be used as a column-name suffix.
    #[error("norm name `{name}` is not usable as a column suffix: {reason}")]
    InvalidNormName {
        /// The rejected name.
        name: String,
        /// Why.
        reason: String,
    },
    /// A job key string is not 32 lowercase hex digits.
    #[error("`{value}` is not a job key (32 hex digits)")]
    InvalidJobKey {
        /// The rejected text.
        value: String,
    },
    /// A broken invariant of the writer itself (a bug, not a user error): nothing was committed.
    #[error("internal error while writing part files: {what}; nothing was committed, please report this")]
    Internal {
        /// What went wrong.
        what: String,
    },
    /// A row pushed by the engine is inconsistent with the folder's layout.
    #[error("job {job_key}: {reason}")]
    InvalidRow {
        /// The job's key (hex).
        job_key: String,
        /// What is inconsistent.
        reason: String,
    },
    /// A job was pushed twice (already committed, or already waiting for the next commit).
    #[error("job {job_key} was already written to this results folder; the engine must skip committed keys")]
    DuplicateJob {
        /// The job's key (hex).
        job_key: String,
    },
    /// A writer id that cannot name files.
    #[error(
        "`{id}` is not a valid writer id: use 1 to 100 letters, digits, `-` or `_`, starting with a letter \
         or digit (and not `manifest`)"
    )]
    BadWriterId {
        /// The id given.
        id: String,
    },
    /// [`crate::OpenMode::Fresh`] was asked for by a writer other than `main` (one shard must not discard
    /// the results of the others).
    #[error(
        "cannot start {} over from writer `{id}` (a shard): it would discard the other shards' results. \
         Run once with --fresh and without --shard, or delete the folder, then run the shards",
        dir.display()
    )]
    FreshNeedsMainWriter {
        /// The results folder.
        dir: PathBuf,
        /// The writer that asked.
        id: String,
    },
    /// Two writers' manifests in one folder disagree about the study or its layout.
    #[error(
        "{}: writer `{writer}` records {what} {}, writer `{other}` records {}; the folder mixes \
         results of different studies. Re-run with --fresh (without --shard) or choose another folder",
        dir.display(),
        values.0,
        values.1
    )]
    WritersDisagree {
        /// The results folder.
        dir: PathBuf,
        /// One writer.
        writer: String,
        /// The writer it was compared with.
        other: String,
        /// What differs.
        what: &'static str,
        /// The first writer's value and the other writer's.
        values: Box<(String, String)>,
    },
}

/// Short alias used throughout the crate.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Attach a path and an operation name to an I/O error.
pub(crate) fn io_err(
    op: &'static str,
    path: impl Into<PathBuf>,
) -> impl FnOnce(std::io::Error) -> StoreError {
    let path = path.into();
    move |source| StoreError::Io { op, path, source }
}

/// Attach a path to a Parquet error.
pub(crate) fn pq_err(
    path: impl Into<PathBuf>,
) -> impl FnOnce(parquet::errors::ParquetError) -> StoreError {
    let path = path.into();
    move |source| StoreError::Parquet { path, source }
}
