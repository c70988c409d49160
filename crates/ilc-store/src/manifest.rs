//! The manifest: the one file whose atomic replacement commits work. It names the study (canonical text and
//! hash), the table layout, and every committed part file with its row count and byte size.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{io_err, Result, StoreError};
use crate::layout::{fsync_dir, manifest_path, rename, MANIFEST_DIR, MANIFEST_TMP};
use crate::schema::{NormSet, SignalLayout, Table, SCHEMA_VERSION};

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

/// Read the manifest of `dir`; `Ok(None)` when there is none.
pub fn read_manifest(dir: &Path) -> Result<Option<Manifest>> {
    let path = manifest_path(dir);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err("read", &path)(e)),
    };
    let manifest: Manifest =
        serde_json::from_str(&text).map_err(|e| StoreError::CorruptManifest {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    if manifest.format != FORMAT {
        return Err(StoreError::CorruptManifest {
            path,
            reason: format!("format is `{}`, not `{FORMAT}`", manifest.format),
        });
    }
    Ok(Some(manifest))
}

/// Atomically replace the manifest of `dir`: write a temporary file, fsync it, rename it over the manifest,
/// fsync the folder. Once this returns, the commit is durable; if it fails, the previous manifest stands.
pub(crate) fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<()> {
    let mdir = dir.join(MANIFEST_DIR);
    std::fs::create_dir_all(&mdir).map_err(io_err("create", &mdir))?;
    let tmp = mdir.join(MANIFEST_TMP);
    let text = serde_json::to_string_pretty(manifest).expect("manifest serialises");
    let mut f = File::create(&tmp).map_err(io_err("create", &tmp))?;
    f.write_all(text.as_bytes())
        .map_err(io_err("write", &tmp))?;
    f.sync_all().map_err(io_err("fsync", &tmp))?;
    drop(f);
    rename(&tmp, &manifest_path(dir))?;
    fsync_dir(&mdir)
}
