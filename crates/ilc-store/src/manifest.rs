//! The manifest: the one file whose atomic replacement commits a writer's work. It names the study
//! (canonical text and hash), the table layout, and every committed part file of its writer with its row
//! count and byte size. A folder has one manifest per writer namespace (`_manifest/manifest.json` for
//! `main`, `_manifest/<id>.json` for the others); its committed state is their union.
//!
//! Compaction merges every writer's parts into `main` in one commit of `main`'s manifest, which records
//! in [`Manifest::absorbed`] the generation of each writer manifest it took over; a writer manifest whose
//! generation is not newer than that is ignored (so a crash before the absorbed files are deleted never
//! shows their rows twice).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{io_err, Result, StoreError};
use crate::layout::{
    fsync_dir, manifest_tmp_name, part_owner, rename, writer_manifest_path,
    writer_of_manifest_file, MAIN_WRITER, MANIFEST_DIR,
};
use crate::schema::{NormSet, SignalLayout, Table, SCHEMA_VERSION};

/// Largest `generation` or `next_part` a manifest may record (2^62: far beyond any run, far from overflow).
const MAX_COUNTER: u64 = 1 << 62;

/// Most signal channels (plant outputs or inputs) a manifest may record.
pub const MAX_SIGNAL_CHANNELS: usize = 1 << 16;

/// Value of [`Manifest::format`]: what makes a folder recognisably an ilc-sweep results folder.
pub const FORMAT: &str = "ilc-sweep-results";

/// One committed part file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartEntry {
    /// File name inside the table's folder (`part-000001.parquet`).
    pub file: String,
    /// Rows in the file.
    pub rows: u64,
    /// Exact file size in bytes (checked on open: a damaged committed file is reported, never read).
    pub bytes: u64,
    /// Distinct jobs with rows in the file.
    pub jobs: u64,
    /// Version of the tool that wrote the file.
    pub tool_version: String,
}

/// Contents of `_manifest/manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Table layout version ([`SCHEMA_VERSION`] when written by this build).
    pub schema_version: u32,
    /// Incremented by every commit.
    pub generation: u64,
    /// Number of the next part file to write (part numbers are never reused).
    pub next_part: u64,
    /// Hash of the canonical study text.
    pub study_hash: String,
    /// The canonical study text.
    pub study_text: String,
    /// Version of the tool that wrote the last commit.
    pub tool_version: String,
    /// Recorded norms (per-norm columns of `jobs` and `curves`).
    pub norms: NormSet,
    /// Signal channels (columns of `signals`).
    pub signals: SignalLayout,
    /// Number of committed jobs (rows of all committed `jobs` parts).
    pub committed_jobs: u64,
    /// Committed `jobs` part files.
    pub jobs_parts: Vec<PartEntry>,
    /// Committed `curves` part files.
    pub curves_parts: Vec<PartEntry>,
    /// Committed `signals` part files.
    pub signals_parts: Vec<PartEntry>,
    /// Writer manifests taken over by compaction (only in `main`'s manifest): writer id to the generation
    /// and next part number it had. A manifest of that writer with a generation not above it is ignored.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub absorbed: BTreeMap<String, Absorbed>,
}

/// What `main` recorded about a writer manifest it absorbed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Absorbed {
    /// The absorbed manifest's generation.
    pub generation: u64,
    /// Its next part number (a writer re-created under that id continues from here, so names never repeat).
    pub next_part: u64,
}

impl Manifest {
    /// An empty manifest (no committed parts) for a study.
    pub(crate) fn empty(
        study_hash: &str,
        study_text: &str,
        tool_version: &str,
        norms: NormSet,
        signals: SignalLayout,
    ) -> Self {
        Self {
            format: FORMAT.to_string(),
            schema_version: SCHEMA_VERSION,
            generation: 0,
            next_part: 1,
            study_hash: study_hash.to_string(),
            study_text: study_text.to_string(),
            tool_version: tool_version.to_string(),
            norms,
            signals,
            committed_jobs: 0,
            jobs_parts: Vec::new(),
            curves_parts: Vec::new(),
            signals_parts: Vec::new(),
            absorbed: BTreeMap::new(),
        }
    }

    /// Committed parts of `table`.
    pub fn parts(&self, table: Table) -> &[PartEntry] {
        match table {
            Table::Jobs => &self.jobs_parts,
            Table::Curves => &self.curves_parts,
            Table::Signals => &self.signals_parts,
        }
    }

    pub(crate) fn parts_mut(&mut self, table: Table) -> &mut Vec<PartEntry> {
        match table {
            Table::Jobs => &mut self.jobs_parts,
            Table::Curves => &mut self.curves_parts,
            Table::Signals => &mut self.signals_parts,
        }
    }

    /// Committed rows of `table`.
    pub fn rows(&self, table: Table) -> u64 {
        self.parts(table).iter().map(|p| p.rows).sum()
    }
}

/// Parse the manifest file at `path`; `Ok(None)` when there is none.
fn read_manifest_file(path: &Path) -> Result<Option<Manifest>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        // `_manifest` (or the folder itself) is a file: there is no manifest here.
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => return Ok(None),
        Err(e) => return Err(io_err("read", path)(e)),
    };
    let manifest: Manifest =
        serde_json::from_str(&text).map_err(|e| StoreError::CorruptManifest {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    if manifest.format != FORMAT {
        return Err(StoreError::CorruptManifest {
            path: path.to_path_buf(),
            reason: format!("format is `{}`, not `{FORMAT}`", manifest.format),
        });
    }
    // Every commit adds one to `generation` and every part to `next_part`; values near 2^64 (only
    // a hand edit makes them) would overflow there instead of failing here.
    for (what, n) in [
        ("generation", manifest.generation),
        ("next_part", manifest.next_part),
    ] {
        if n > MAX_COUNTER {
            return Err(StoreError::CorruptManifest {
                path: path.to_path_buf(),
                reason: format!(
                    "{what} is {n}, beyond any count a writer reaches (at most {MAX_COUNTER})"
                ),
            });
        }
    }
    // `committed_jobs` is the number of rows of the committed jobs parts; a manifest that says
    // otherwise was edited (and its count would size tables and add up with other writers').
    let rows = manifest
        .jobs_parts
        .iter()
        .try_fold(0u64, |acc, p| acc.checked_add(p.rows));
    if rows != Some(manifest.committed_jobs) {
        return Err(StoreError::CorruptManifest {
            path: path.to_path_buf(),
            reason: match rows {
                Some(r) => format!(
                    "committed_jobs is {} but its jobs parts hold {r} rows",
                    manifest.committed_jobs
                ),
                None => "the row counts of its jobs parts add up to more than 2^64".to_string(),
            },
        });
    }
    // Part names are joined to the table folders to read, stat, rename and delete files: a name that
    // is not one this store writes (`../../x`, an absolute path, a sub-folder) would reach outside the
    // results folder, so it makes the manifest unusable rather than being followed.
    for table in Table::ALL {
        for (i, part) in manifest.parts(table).iter().enumerate() {
            if part_owner(&part.file).is_none() {
                return Err(StoreError::CorruptManifest {
                    path: path.to_path_buf(),
                    reason: format!(
                        "{}_parts[{i}].file is `{}`, not a part file name of this store \
                         (`part-NNNNNN.parquet` or `part-<writer>-NNNNNN.parquet`, no folders)",
                        table.name(),
                        part.file.escape_debug()
                    ),
                });
            }
        }
    }
    // The channel counts size the signals table's schema (one column per channel): a hand-edited
    // count of 10^9 would otherwise build a billion column names before anything is read.
    for (what, n) in [
        ("signals.outputs", manifest.signals.outputs),
        ("signals.inputs", manifest.signals.inputs),
    ] {
        if !(1..=MAX_SIGNAL_CHANNELS).contains(&n) {
            return Err(StoreError::CorruptManifest {
                path: path.to_path_buf(),
                reason: format!("{what} is {n}, not a channel count in 1..={MAX_SIGNAL_CHANNELS}"),
            });
        }
    }
    Ok(Some(manifest))
}

/// Read the manifest of writer `id` in `dir` as it is on disk (absorbed or not); `Ok(None)` when there is
/// none.
pub fn read_writer_manifest(dir: &Path, id: &str) -> Result<Option<Manifest>> {
    read_manifest_file(&writer_manifest_path(dir, id))
}

/// Writer ids that have a manifest file in `dir` (`main` first, then by name).
pub fn manifest_writers(dir: &Path) -> Result<Vec<String>> {
    let mdir = dir.join(MANIFEST_DIR);
    let entries = match std::fs::read_dir(&mdir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => return Ok(Vec::new()),
        Err(e) => return Err(io_err("list", &mdir)(e)),
    };
    let mut ids = Vec::new();
    for entry in entries {
        let entry = entry.map_err(io_err("list", &mdir))?;
        if let Some(id) = writer_of_manifest_file(&entry.file_name().to_string_lossy()) {
            ids.push(id);
        }
    }
    ids.sort_by(|a, b| (a != MAIN_WRITER, a).cmp(&(b != MAIN_WRITER, b)));
    Ok(ids)
}

/// Whether `main`'s manifest says the manifest of writer `id` at `generation` was absorbed by compaction.
pub(crate) fn is_absorbed(main: Option<&Manifest>, id: &str, generation: u64) -> bool {
    id != MAIN_WRITER
        && main
            .and_then(|m| m.absorbed.get(id))
            .is_some_and(|a| generation <= a.generation)
}

/// The live manifests of `dir`, `main` first: every writer's manifest except those absorbed by compaction.
/// A writer that has no manifest yet (or whose manifest was absorbed) is absent. A manifest removed
/// between listing and reading (absorbed meanwhile) is skipped.
pub fn read_live_manifests(dir: &Path) -> Result<Vec<(String, Manifest)>> {
    let ids = manifest_writers(dir)?;
    let main = read_writer_manifest(dir, MAIN_WRITER)?;
    let mut out = Vec::new();
    for id in ids {
        let m = if id == MAIN_WRITER {
            main.clone()
        } else {
            read_writer_manifest(dir, &id)?
        };
        let Some(m) = m else { continue };
        if is_absorbed(main.as_ref(), &id, m.generation) {
            continue;
        }
        out.push((id, m));
    }
    Ok(out)
}

/// Check that writer `id`'s manifest `m` describes the same study and layout as `base` (writer `base_id`).
pub(crate) fn check_same_study(
    dir: &Path,
    (id, m): (&str, &Manifest),
    (base_id, base): (&str, &Manifest),
) -> Result<()> {
    let differ = |what: &'static str, found: String, expected: String| {
        Err(StoreError::WritersDisagree {
            dir: dir.to_path_buf(),
            writer: id.to_string(),
            other: base_id.to_string(),
            what,
            values: Box::new((found, expected)),
        })
    };
    if m.study_hash != base.study_hash {
        return differ("study hash", m.study_hash.clone(), base.study_hash.clone());
    }
    if m.schema_version != base.schema_version {
        return differ(
            "schema version",
            m.schema_version.to_string(),
            base.schema_version.to_string(),
        );
    }
    if m.norms != base.norms {
        return differ(
            "recorded norms",
            m.norms.names().join(","),
            base.norms.names().join(","),
        );
    }
    if m.signals != base.signals {
        return differ(
            "signal channels",
            format!("{:?}", m.signals),
            format!("{:?}", base.signals),
        );
    }
    Ok(())
}

/// The union of live manifests (see [`read_live_manifests`]): one manifest listing every committed part
/// of every writer, its `committed_jobs` and `generation` summed. All writers must record the same study
/// ([`StoreError::WritersDisagree`] otherwise).
pub(crate) fn union_manifest(dir: &Path, live: &[(String, Manifest)]) -> Result<Option<Manifest>> {
    let Some((base_id, base)) = live.first() else {
        return Ok(None);
    };
    let mut union = base.clone();
    for (id, m) in &live[1..] {
        check_same_study(dir, (id, m), (base_id, base))?;
        union.generation = union.generation.saturating_add(m.generation);
        union.committed_jobs = union.committed_jobs.saturating_add(m.committed_jobs);
        union.jobs_parts.extend(m.jobs_parts.iter().cloned());
        union.curves_parts.extend(m.curves_parts.iter().cloned());
        union.signals_parts.extend(m.signals_parts.iter().cloned());
    }
    Ok(Some(union))
}

/// Read the committed state of `dir`: the union of every writer's live manifest (for a folder written by
/// one unsharded run, just `_manifest/manifest.json`); `Ok(None)` when there is none. Its `parts` list
/// every committed part file of every writer, `committed_jobs` counts them all.
pub fn read_manifest(dir: &Path) -> Result<Option<Manifest>> {
    union_manifest(dir, &read_live_manifests(dir)?)
}

/// Atomically replace the manifest of writer `id` in `dir`: write a temporary file, fsync it, rename it
/// over the manifest, fsync the folder. Once this returns, the commit is durable; if it fails, the
/// previous manifest stands.
pub(crate) fn write_manifest(dir: &Path, id: &str, manifest: &Manifest) -> Result<()> {
    let mdir = dir.join(MANIFEST_DIR);
    std::fs::create_dir_all(&mdir).map_err(io_err("create", &mdir))?;
    let tmp = mdir.join(manifest_tmp_name(id));
    let text = serde_json::to_string_pretty(manifest).expect("manifest serialises");
    let mut f = File::create(&tmp).map_err(io_err("create", &tmp))?;
    f.write_all(text.as_bytes())
        .map_err(io_err("write", &tmp))?;
    f.sync_all().map_err(io_err("fsync", &tmp))?;
    drop(f);
    rename(&tmp, &writer_manifest_path(dir, id))?;
    fsync_dir(&mdir)
}

/// Remove the manifest of writer `id` (after `main` absorbed it); returns its path if it existed.
pub(crate) fn remove_writer_manifest(dir: &Path, id: &str) -> Result<Option<PathBuf>> {
    let path = writer_manifest_path(dir, id);
    Ok(crate::layout::remove_file(&path)?.then_some(path))
}
