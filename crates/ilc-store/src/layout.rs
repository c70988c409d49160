//! Names and places inside a results folder, and the durable-rename helpers every commit uses.
//!
//! ```text
//! DIR/
//!   _lock                       exclusive lock of the writing process (pid, host, start time)
//!   _manifest/manifest.json     the single commit point: study, layout, committed part files
//!   _staging/part-000002.parquet   being written, or committed but not yet moved (rolled forward)
//!   jobs/part-000001.parquet    committed part files (only files listed in the manifest)
//!   curves/...  signals/...
//! ```
//! Every bookkeeping name starts with `_` or `.`, and part files are written in `_staging/` and moved into
//! the table folders only once committed, so the table folders hold nothing but committed parts:
//! `DIR/jobs/*.parquet` globs and pyarrow/Polars/DuckDB directory reads see exactly the committed rows
//! (Polars' directory scan does not skip hidden files; it refuses a folder with mixed extensions).

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{io_err, Result};
use crate::schema::Table;

/// The lock file, directly under the results folder.
pub const LOCK_FILE: &str = "_lock";
/// The manifest's folder, directly under the results folder.
pub const MANIFEST_DIR: &str = "_manifest";
/// The manifest file inside [`MANIFEST_DIR`].
pub const MANIFEST_FILE: &str = "manifest.json";
/// Folder (directly under the results folder) where part files are written before they are committed.
pub const STAGING_DIR: &str = "_staging";
/// Temporary manifest name (written, fsynced, renamed over [`MANIFEST_FILE`]).
pub(crate) const MANIFEST_TMP: &str = ".manifest.json.tmp";

/// Path of the manifest of results folder `dir`.
pub fn manifest_path(dir: &Path) -> PathBuf {
    dir.join(MANIFEST_DIR).join(MANIFEST_FILE)
}

/// Folder of `table` inside results folder `dir`.
pub fn table_dir(dir: &Path, table: Table) -> PathBuf {
    dir.join(table.name())
}

/// Committed name of part number `seq`.
pub(crate) fn part_name(seq: u64) -> String {
    format!("part-{seq:06}.parquet")
}

/// Staging folder: part files of all tables are written here (part numbers are unique across tables) and
/// moved into their table folder once committed.
pub fn staging_dir(dir: &Path) -> PathBuf {
    dir.join(STAGING_DIR)
}

/// Make the entries of directory `dir` (creations, renames, deletions) durable.
pub(crate) fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io_err("fsync folder", dir))
}

/// Rename `from` to `to` (same folder).
pub(crate) fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(io_err("rename into place", from))
}

/// Remove a file, ignoring "not found".
pub(crate) fn remove_file(path: &Path) -> Result<bool> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(io_err("remove", path)(e)),
    }
}
