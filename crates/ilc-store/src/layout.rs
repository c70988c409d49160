//! Names and places inside a results folder, and the durable-rename helpers every commit uses.
//!
//! ```text
//! DIR/
//!   _lock                       lock of the `main` writer (pid, host, start time)
//!   _lock.shard-3-of-8          lock of writer `shard-3-of-8` (one per writer namespace)
//!   _manifest/manifest.json     commit point of the `main` writer: study, layout, committed part files
//!   _manifest/shard-3-of-8.json commit point of writer `shard-3-of-8`
//!   _staging/part-000002.parquet   `main`: being written, or committed but not yet moved (rolled forward)
//!   _staging/shard-3-of-8/part-shard-3-of-8-000002.parquet   the same for writer `shard-3-of-8`
//!   jobs/part-000001.parquet    committed part files (only files listed in some manifest)
//!   jobs/part-shard-3-of-8-000001.parquet
//!   curves/...  signals/...
//! ```
//!
//! Several writers can fill one folder at once (the array tasks of a Slurm job, one per shard): each has
//! a *writer id* (`main` for an unsharded run, `shard-I-of-N` for `--shard I/N`) naming its own manifest,
//! lock, staging folder and part files, so their commits never touch each other's files. The folder's
//! committed state is the union of all writers' manifests (see [`crate::manifest::read_manifest`]).
//! Every bookkeeping name starts with `_` or `.`, and part files are written in `_staging/` and moved into
//! the table folders only once committed, so the table folders hold nothing but committed parts:
//! `DIR/jobs/*.parquet` globs and pyarrow/Polars/DuckDB directory reads see exactly the committed rows
//! (Polars' directory scan does not skip hidden files; it refuses a folder with mixed extensions).

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{io_err, Result, StoreError};
use crate::schema::Table;

/// The lock file, directly under the results folder.
pub const LOCK_FILE: &str = "_lock";
/// The manifest's folder, directly under the results folder.
pub const MANIFEST_DIR: &str = "_manifest";
/// The manifest file inside [`MANIFEST_DIR`].
pub const MANIFEST_FILE: &str = "manifest.json";
/// Folder (directly under the results folder) where part files are written before they are committed.
pub const STAGING_DIR: &str = "_staging";
/// Temporary manifest name of the `main` writer (written, fsynced, renamed over [`MANIFEST_FILE`]).
pub(crate) const MANIFEST_TMP: &str = ".manifest.json.tmp";

/// Path of the manifest of results folder `dir`.
pub fn manifest_path(dir: &Path) -> PathBuf {
    dir.join(MANIFEST_DIR).join(MANIFEST_FILE)
}

/// Folder of `table` inside results folder `dir`.
pub fn table_dir(dir: &Path, table: Table) -> PathBuf {
    dir.join(table.name())
}

/// Writer id of an unsharded run (and the namespace compaction merges everything into).
pub const MAIN_WRITER: &str = "main";

/// Check a writer id: 1 to 100 ASCII letters, digits, `-` or `_`, starting with a letter or digit, and
/// not `manifest` (reserved for the `main` writer's manifest file name).
pub fn validate_writer_id(id: &str) -> Result<()> {
    let ok = !id.is_empty()
        && id.len() <= 100
        && id.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        && id != "manifest";
    if ok {
        Ok(())
    } else {
        Err(StoreError::BadWriterId { id: id.to_string() })
    }
}

/// The writer id of shard `index` of `count` (`shard-3-of-8`).
pub fn shard_writer_id(index: u64, count: u64) -> String {
    format!("shard-{index}-of-{count}")
}

/// Parse a writer id made by [`shard_writer_id`] back into (index, count).
pub fn parse_shard_writer_id(id: &str) -> Option<(u64, u64)> {
    let rest = id.strip_prefix("shard-")?;
    let (i, n) = rest.split_once("-of-")?;
    Some((i.parse().ok()?, n.parse().ok()?))
}

/// Manifest file name of writer `id` inside [`MANIFEST_DIR`].
pub fn manifest_file_name(id: &str) -> String {
    if id == MAIN_WRITER {
        MANIFEST_FILE.to_string()
    } else {
        format!("{id}.json")
    }
}

/// Writer id of a manifest file name (`manifest.json` is `main`); `None` for other files.
pub fn writer_of_manifest_file(name: &str) -> Option<String> {
    if name == MANIFEST_FILE {
        return Some(MAIN_WRITER.to_string());
    }
    let id = name.strip_suffix(".json")?;
    validate_writer_id(id).ok()?;
    Some(id.to_string())
}

/// Path of the manifest of writer `id` in results folder `dir`.
pub fn writer_manifest_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(MANIFEST_DIR).join(manifest_file_name(id))
}

/// Temporary manifest name of writer `id` (written, fsynced, renamed over its manifest).
pub(crate) fn manifest_tmp_name(id: &str) -> String {
    if id == MAIN_WRITER {
        MANIFEST_TMP.to_string()
    } else {
        format!(".{id}.json.tmp")
    }
}

/// Lock file name of writer `id`, directly under the results folder.
pub fn lock_file_name(id: &str) -> String {
    if id == MAIN_WRITER {
        LOCK_FILE.to_string()
    } else {
        format!("{LOCK_FILE}.{id}")
    }
}

/// Writer id of a lock file name (`_lock` is `main`); `None` for other names.
pub fn writer_of_lock_file(name: &str) -> Option<String> {
    if name == LOCK_FILE {
        return Some(MAIN_WRITER.to_string());
    }
    let id = name.strip_prefix(LOCK_FILE)?.strip_prefix('.')?;
    validate_writer_id(id).ok()?;
    Some(id.to_string())
}

/// Committed name of part number `seq` of writer `id` (`part-000001.parquet` for `main`,
/// `part-<id>-000001.parquet` otherwise), so parts of different writers never collide.
pub(crate) fn part_name(id: &str, seq: u64) -> String {
    if id == MAIN_WRITER {
        format!("part-{seq:06}.parquet")
    } else {
        format!("part-{id}-{seq:06}.parquet")
    }
}

/// The writer whose namespace a part file name belongs to; `None` if it is not a part file name.
pub fn part_owner(name: &str) -> Option<String> {
    let stem = name.strip_prefix("part-")?.strip_suffix(".parquet")?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    match stem.rsplit_once('-') {
        Some((id, seq)) if digits(seq) && validate_writer_id(id).is_ok() => Some(id.to_string()),
        Some(_) => None,
        None if digits(stem) => Some(MAIN_WRITER.to_string()),
        None => None,
    }
}

/// Staging folder of the `main` writer: its part files of all tables are written here (part numbers are
/// unique across tables) and moved into their table folder once committed.
pub fn staging_dir(dir: &Path) -> PathBuf {
    dir.join(STAGING_DIR)
}

/// Staging folder of writer `id`: [`staging_dir`] for `main`, `_staging/<id>/` otherwise.
pub fn writer_staging_dir(dir: &Path, id: &str) -> PathBuf {
    if id == MAIN_WRITER {
        staging_dir(dir)
    } else {
        staging_dir(dir).join(id)
    }
}

/// Make the entries of directory `dir` (creations, renames, deletions) durable.
pub(crate) fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io_err("fsync folder", dir))
}

/// Start writing `file`'s dirty pages back to disk, without waiting for them: the fsync that
/// makes the file durable then has less left to wait for (a commit appends a part's row groups
/// one by one and fsyncs it at the end: bench-e3's 12 MB curves part waited 20-27 ms in its
/// fsync, 15-23 ms with this after each row group). Only a hint: Linux's `sync_file_range`,
/// nothing elsewhere; an I/O error it meets is reported by that fsync.
pub(crate) fn start_writeback(file: &File) {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // SAFETY: sync_file_range reads only its integer arguments; the descriptor stays open
        // while `file` is borrowed. Offset 0 and length 0 mean the whole file.
        let _ =
            unsafe { libc::sync_file_range(file.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
    }
    #[cfg(not(target_os = "linux"))]
    let _ = file;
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
