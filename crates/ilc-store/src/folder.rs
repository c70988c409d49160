//! Recognising a results folder, and bringing one back to exactly its committed state after a crash:
//! roll committed-but-unrenamed parts forward, delete everything the manifest does not list, and check the
//! committed files are intact.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::error::{io_err, Result, StoreError};
use crate::key::JobKey;
use crate::layout::{
    fsync_dir, manifest_tmp_name, part_owner, remove_file, rename, staging_dir, table_dir,
    writer_of_lock_file, writer_of_manifest_file, writer_staging_dir, MAIN_WRITER, MANIFEST_DIR,
    STAGING_DIR,
};
use crate::manifest::{manifest_writers, Manifest, PartEntry};
use crate::part::read_job_keys;
use crate::schema::{Table, TableSchemas};

/// What a folder is, before anything is written to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum FolderKind {
    /// It does not exist.
    Missing,
    /// It exists and holds nothing but (possibly) bookkeeping an interrupted first open could leave.
    Empty,
    /// It has our manifest.
    Results,
    /// It holds something else: never written to or deleted from.
    Foreign(String),
}

fn is_lock_leftover(name: &str) -> bool {
    name.starts_with(".lock-") && name.ends_with(".tmp")
}

/// Classify `dir` (read-only).
pub(crate) fn classify(dir: &Path) -> Result<FolderKind> {
    if !manifest_writers(dir)?.is_empty() {
        return Ok(FolderKind::Results);
    }
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(FolderKind::Missing),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
            return Err(StoreError::NotAFolder {
                path: dir.to_path_buf(),
            })
        }
        Err(e) => return Err(io_err("list", dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(io_err("list", dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let is_dir = entry
            .file_type()
            .map_err(io_err("stat", entry.path()))?
            .is_dir();
        let ours = match name.as_str() {
            n if writer_of_lock_file(n).is_some() => !is_dir,
            n if is_lock_leftover(n) => !is_dir,
            MANIFEST_DIR => is_dir && only_tmp_files(&entry.path())?,
            STAGING_DIR => is_dir,
            // The Slurm scripts (`ilc-sweep slurm` writes them before any task runs) and collect's marker.
            "_slurm" => is_dir,
            "_SUCCESS" => !is_dir,
            "jobs" | "curves" | "signals" => is_dir && only_tmp_files(&entry.path())?,
            _ => false,
        };
        if !ours {
            // Another writer may have committed its first parts while we listed.
            if !manifest_writers(dir)?.is_empty() {
                return Ok(FolderKind::Results);
            }
            return Ok(FolderKind::Foreign(name));
        }
    }
    Ok(FolderKind::Empty)
}

/// True if `dir` holds only `.…tmp` files (what an interrupted first commit can leave).
fn only_tmp_files(dir: &Path) -> Result<bool> {
    for entry in std::fs::read_dir(dir).map_err(io_err("list", dir))? {
        let entry = entry.map_err(io_err("list", dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !(name.starts_with('.') && name.ends_with(".tmp")) {
            return Ok(false);
        }
    }
    Ok(true)
}

/// What recovery did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Recovery {
    /// Uncommitted leftovers deleted (temporary files, parts not in the manifest, stray files).
    pub removed: Vec<PathBuf>,
    /// Committed parts found under their temporary name (crash between commit and rename) and renamed.
    pub rolled_forward: Vec<PathBuf>,
    /// Things left alone but worth saying (sub-folders inside table folders).
    pub warnings: Vec<String>,
}

/// Bring writer `id`'s namespace of `dir` to exactly the state its manifest `own` describes. Must be called
/// with that writer's lock held. `all` is the union of every live manifest of the folder: a file listed
/// there is never touched. Only files of this writer's namespace (part names carrying its id, its staging
/// folder, its temporary manifest) and files that are no part file of any writer are cleaned up, so
/// writers of other namespaces can be committing meanwhile.
pub(crate) fn recover(dir: &Path, id: &str, own: &Manifest, all: &Manifest) -> Result<Recovery> {
    recover_leaving(dir, id, own, all, &HashSet::new())
}

/// [`recover`], leaving the files in `leave` alone (unlisted files that the caller removes
/// itself: a fresh start's old parts, see [`crate::ResultsWriter::open`]).
pub(crate) fn recover_leaving(
    dir: &Path,
    id: &str,
    own: &Manifest,
    all: &Manifest,
    leave: &HashSet<PathBuf>,
) -> Result<Recovery> {
    let mut rec = Recovery::default();
    let sdir = writer_staging_dir(dir, id);
    std::fs::create_dir_all(&sdir).map_err(io_err("create", &sdir))?;
    for table in Table::ALL {
        let tdir = table_dir(dir, table);
        std::fs::create_dir_all(&tdir).map_err(io_err("create", &tdir))?;
        let listed: HashSet<&str> = all
            .parts(table)
            .iter()
            .chain(own.parts(table))
            .map(|p| p.file.as_str())
            .collect();
        let mut changed = false;
        // Roll forward first: a listed part present only in the staging folder was committed.
        for part in own.parts(table) {
            let path = tdir.join(&part.file);
            let staged = sdir.join(&part.file);
            if !path.exists() && staged.exists() {
                rename(&staged, &path)?;
                rec.rolled_forward.push(path);
                changed = true;
            }
        }
        for entry in std::fs::read_dir(&tdir).map_err(io_err("list", &tdir))? {
            let entry = entry.map_err(io_err("list", &tdir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if listed.contains(name.as_str()) || leave.contains(&entry.path()) {
                continue;
            }
            if entry
                .file_type()
                .map_err(io_err("stat", entry.path()))?
                .is_dir()
            {
                rec.warnings.push(format!(
                    "left sub-folder {} alone; readers of {} may pick it up",
                    entry.path().display(),
                    tdir.display()
                ));
                continue;
            }
            // Another writer's uncommitted-looking part may be committed by it right now: leave it.
            match part_owner(&name) {
                Some(owner) if owner != id => continue,
                _ => {}
            }
            remove_file(&entry.path())?;
            rec.removed.push(entry.path());
            changed = true;
        }
        if changed {
            fsync_dir(&tdir)?;
        }
        for part in own.parts(table) {
            check_part_size(&tdir.join(&part.file), part)?;
        }
    }
    // Everything left in this writer's staging is uncommitted (or a copy of a part already moved). The
    // `main` writer's staging folder holds the other writers' staging folders: those are left alone.
    let mut staged_removed = false;
    for entry in std::fs::read_dir(&sdir).map_err(io_err("list", &sdir))? {
        let entry = entry.map_err(io_err("list", &sdir))?;
        if entry
            .file_type()
            .map_err(io_err("stat", entry.path()))?
            .is_dir()
        {
            if id == MAIN_WRITER {
                continue;
            }
            std::fs::remove_dir_all(entry.path()).map_err(io_err("remove", entry.path()))?;
        } else {
            remove_file(&entry.path())?;
        }
        rec.removed.push(entry.path());
        staged_removed = true;
    }
    if staged_removed {
        fsync_dir(&sdir)?;
    }
    let tmp = dir.join(MANIFEST_DIR).join(manifest_tmp_name(id));
    if remove_file(&tmp)? {
        rec.removed.push(tmp);
    }
    if id == MAIN_WRITER {
        // Other stray files in the manifest folder (not a manifest, not another writer's temporary).
        let mdir = dir.join(MANIFEST_DIR);
        if let Ok(entries) = std::fs::read_dir(&mdir) {
            for entry in entries {
                let entry = entry.map_err(io_err("list", &mdir))?;
                let name = entry.file_name().to_string_lossy().into_owned();
                let is_file = entry
                    .file_type()
                    .map_err(io_err("stat", entry.path()))?
                    .is_file();
                let keep = writer_of_manifest_file(&name).is_some()
                    || (name.starts_with('.') && name.ends_with(".json.tmp"));
                if is_file && !keep {
                    remove_file(&entry.path())?;
                    rec.removed.push(entry.path());
                }
            }
        }
    }
    for entry in std::fs::read_dir(dir).map_err(io_err("list", dir))? {
        let entry = entry.map_err(io_err("list", dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        // Only the leftovers of lock attempts by processes that are gone would linger; a concurrent
        // acquirer's temporary is removed by it within microseconds, so one older than a minute is stale.
        if name.starts_with(".lock-stale-") && name.ends_with(".tmp") {
            let old = entry
                .metadata()
                .ok()
                .and_then(|m| m.modified().ok())
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age.as_secs() >= 60);
            if old {
                remove_file(&entry.path())?;
                rec.removed.push(entry.path());
            }
        }
    }
    Ok(rec)
}

/// Remove committed-looking files of namespaces that no live manifest lists (what a crash of `--fresh` or
/// of compaction between its commit and its clean-up leaves). Only safe with every writer's lock held.
pub(crate) fn remove_unlisted_parts(dir: &Path, all: &Manifest) -> Result<Vec<PathBuf>> {
    let files = unlisted_files(dir, all)?;
    remove_files(&files)?;
    Ok(files)
}

/// Removes `files` (those already gone are fine), stopping at the first error.
pub(crate) fn remove_files(files: &[PathBuf]) -> Result<()> {
    for path in files {
        remove_file(path)?;
    }
    Ok(())
}

/// The files in the table folders of `dir` that `all` does not list (what
/// [`remove_unlisted_parts`] removes).
pub(crate) fn unlisted_files(dir: &Path, all: &Manifest) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for table in Table::ALL {
        let tdir = table_dir(dir, table);
        let listed: HashSet<&str> = all.parts(table).iter().map(|p| p.file.as_str()).collect();
        let Ok(entries) = std::fs::read_dir(&tdir) else {
            continue;
        };
        for entry in entries {
            let entry = entry.map_err(io_err("list", &tdir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let is_file = entry
                .file_type()
                .map_err(io_err("stat", entry.path()))?
                .is_file();
            if is_file && !listed.contains(name.as_str()) {
                found.push(entry.path());
            }
        }
    }
    Ok(found)
}

/// Every writer id the folder knows of: those with a manifest file or a lock file (`main` first).
pub(crate) fn known_writers(dir: &Path) -> Result<Vec<String>> {
    let mut ids = manifest_writers(dir)?;
    for entry in std::fs::read_dir(dir).map_err(io_err("list", dir))? {
        let entry = entry.map_err(io_err("list", dir))?;
        if let Some(id) = writer_of_lock_file(&entry.file_name().to_string_lossy()) {
            if !ids.contains(&id) {
                ids.push(id);
            }
        }
    }
    let sdir = staging_dir(dir);
    if let Ok(entries) = std::fs::read_dir(&sdir) {
        for entry in entries {
            let entry = entry.map_err(io_err("list", &sdir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if entry.file_type().is_ok_and(|t| t.is_dir())
                && crate::layout::validate_writer_id(&name).is_ok()
                && !ids.contains(&name)
            {
                ids.push(name);
            }
        }
    }
    ids.sort_by(|a, b| (a != MAIN_WRITER, a).cmp(&(b != MAIN_WRITER, b)));
    Ok(ids)
}

/// A committed part file `path` exists and has the byte size its manifest entry `part` records;
/// [`StoreError::CommittedPartDamaged`] naming it otherwise.
pub(crate) fn check_part_size(path: &Path, part: &PartEntry) -> Result<()> {
    let damaged = |reason: String| StoreError::CommittedPartDamaged {
        path: path.to_path_buf(),
        reason,
    };
    match std::fs::metadata(path) {
        Ok(m) if m.len() == part.bytes => Ok(()),
        Ok(m) => Err(damaged(format!(
            "{} bytes long, the manifest recorded {}",
            m.len(),
            part.bytes
        ))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(damaged("missing".to_string())),
        Err(e) => Err(io_err("stat", path)(e)),
    }
}

/// The error for a committed part file `path` holding `rows` rows where its manifest entry `part`
/// records another number.
pub(crate) fn rows_mismatch(path: PathBuf, rows: u64, part: &PartEntry) -> StoreError {
    StoreError::CommittedPartDamaged {
        path,
        reason: format!("holding {rows} rows, the manifest recorded {}", part.rows),
    }
}

/// Largest capacity reserved up front from a count a manifest states (more grows as keys are read).
pub(crate) const CAPACITY_HINT_CAP: u64 = 1 << 20;

/// Committed job keys: the `job_key` column of every committed `jobs` part (the jobs table is the one
/// source of truth). Also returns how many keys occurred more than once (0 unless files were edited).
pub(crate) fn load_keys(
    dir: &Path,
    manifest: &Manifest,
    schemas: &TableSchemas,
) -> Result<(HashSet<JobKey>, u64)> {
    // The count is only a capacity hint: a hand-edited manifest may claim any number.
    let mut keys = HashSet::with_capacity(manifest.committed_jobs.min(CAPACITY_HINT_CAP) as usize);
    let mut duplicates = 0;
    for part in manifest.parts(Table::Jobs) {
        let mut path = table_dir(dir, Table::Jobs).join(&part.file);
        if !path.exists() {
            // Committed by another writer a moment ago and not yet moved out of its staging folder.
            if let Some(owner) = part_owner(&part.file) {
                let staged = writer_staging_dir(dir, &owner).join(&part.file);
                if staged.exists() {
                    path = staged;
                }
            }
        }
        let found = read_job_keys(&path, &schemas.jobs)?;
        if found.len() as u64 != part.rows {
            return Err(rows_mismatch(path, found.len() as u64, part));
        }
        for k in found {
            if !keys.insert(k) {
                duplicates += 1;
            }
        }
    }
    Ok((keys, duplicates))
}
