//! Reading a results folder from Rust (for `ilc-sweep summary`, `collect`, tests): only the part files the
//! manifest lists are ever read, whatever else lies in the folder.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::{Result, StoreError};
use crate::folder::{
    check_part_size, known_writers, recover, remove_unlisted_parts, rows_mismatch, Recovery,
};
use crate::key::JobKey;
use crate::layout::{part_owner, table_dir, writer_staging_dir, MAIN_WRITER};
use crate::lock::FolderLock;
use crate::manifest::{
    read_live_manifests, remove_writer_manifest, union_manifest, write_manifest, Absorbed, Manifest,
};
use crate::merge::merge_tables;
use crate::part::{read_job_keys, read_row_count, FileMeta};
use crate::record::{CurveRows, JobRow, SignalRows};
use crate::rows::{PartRows, TableRow};
use crate::schema::{Table, TableSchemas, SCHEMA_VERSION};
use crate::sink::WriteCtx;
use crate::writer::WriterOptions;

/// The live manifests of `dir` and their union ([`StoreError::NoResults`] if there is none).
fn read_committed(dir: &Path) -> Result<(Vec<(String, Manifest)>, Manifest)> {
    let live = read_live_manifests(dir)?;
    for (_, m) in &live {
        if m.schema_version != SCHEMA_VERSION {
            return Err(StoreError::SchemaVersion {
                dir: dir.to_path_buf(),
                found: m.schema_version,
                supported: SCHEMA_VERSION,
            });
        }
    }
    let union = union_manifest(dir, &live)?.ok_or_else(|| StoreError::NoResults {
        dir: dir.to_path_buf(),
    })?;
    Ok((live, union))
}

/// Read-only view of a results folder's committed state: the union of every writer's manifest. Takes no
/// lock and changes nothing, so it can be used while runs are writing (it sees, per writer, the commit
/// current when it was opened).
#[derive(Debug, Clone)]
pub struct ResultsReader {
    dir: PathBuf,
    writers: Vec<(String, Manifest)>,
    manifest: Manifest,
    schemas: TableSchemas,
}

impl ResultsReader {
    /// Open `dir` ([`StoreError::NoResults`] if it has no manifest).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let (writers, manifest) = read_committed(&dir)?;
        let schemas = TableSchemas::new(manifest.norms.clone(), manifest.signals);
        Ok(Self {
            dir,
            writers,
            manifest,
            schemas,
        })
    }

    /// The live manifest of each writer (`main` first), as read when the reader was opened.
    pub fn writers(&self) -> &[(String, Manifest)] {
        &self.writers
    }

    /// Committed job keys of each writer (`main` first); a key committed by two writers appears under both.
    pub fn committed_keys_by_writer(&self) -> Result<Vec<(String, Vec<JobKey>)>> {
        let mut out = Vec::with_capacity(self.writers.len());
        for (id, m) in &self.writers {
            let mut keys =
                Vec::with_capacity(m.committed_jobs.min(crate::folder::CAPACITY_HINT_CAP) as usize);
            for p in m.parts(Table::Jobs) {
                keys.extend(read_job_keys(
                    &self.part_path(Table::Jobs, &p.file),
                    &self.schemas.jobs,
                )?);
            }
            out.push((id.clone(), keys));
        }
        Ok(out)
    }

    fn part_path(&self, table: Table, file: &str) -> PathBuf {
        let path = table_dir(&self.dir, table).join(file);
        if path.exists() {
            return path;
        }
        let owner = part_owner(file).unwrap_or_else(|| MAIN_WRITER.to_string());
        let tmp = writer_staging_dir(&self.dir, &owner).join(file);
        if tmp.exists() {
            tmp
        } else {
            path
        }
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The union of the committed manifests (all writers' parts; `committed_jobs` summed).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The study's schemas.
    pub fn schemas(&self) -> &TableSchemas {
        &self.schemas
    }

    /// Paths of the committed part files of `table` (of all writers). A part committed just before a crash
    /// may still sit in its writer's staging folder (until that writer's next open moves it); that path is
    /// returned then.
    pub fn part_paths(&self, table: Table) -> Vec<PathBuf> {
        self.manifest
            .parts(table)
            .iter()
            .map(|p| self.part_path(table, &p.file))
            .collect()
    }

    /// Keys of all committed jobs.
    pub fn committed_keys(&self) -> Result<BTreeSet<JobKey>> {
        let mut keys = BTreeSet::new();
        for path in self.part_paths(Table::Jobs) {
            keys.extend(read_job_keys(&path, &self.schemas.jobs)?);
        }
        Ok(keys)
    }

    fn rows<T: TableRow>(&self) -> TableRows<T> {
        TableRows {
            paths: self.part_paths(T::TABLE).into(),
            current: None,
            schemas: self.schemas.clone(),
        }
    }

    /// All committed `jobs` rows (part by part; each part sorted by key).
    pub fn jobs(&self) -> TableRows<JobRow> {
        self.rows()
    }

    /// All committed curves, one [`CurveRows`] per job.
    pub fn curves(&self) -> TableRows<CurveRows> {
        self.rows()
    }

    /// All committed signals, one [`SignalRows`] per (job, trial).
    pub fn signals(&self) -> TableRows<SignalRows> {
        self.rows()
    }

    /// Check every committed part file of every table against its manifest entry without reading
    /// its data: it exists, has the recorded byte size, and its footer holds the recorded number of
    /// rows. [`StoreError::CommittedPartDamaged`] (naming the file) otherwise.
    pub fn verify_parts(&self) -> Result<()> {
        for table in Table::ALL {
            for part in self.manifest.parts(table) {
                let path = self.part_path(table, &part.file);
                check_part_size(&path, part)?;
                let rows = match read_row_count(&path) {
                    Ok(rows) => rows,
                    Err(StoreError::Parquet { source, .. }) => {
                        return Err(StoreError::CommittedPartDamaged {
                            path,
                            reason: format!("not a readable Parquet file ({source})"),
                        })
                    }
                    Err(e) => return Err(e),
                };
                if rows != part.rows {
                    return Err(rows_mismatch(path, rows, part));
                }
            }
        }
        Ok(())
    }

    /// Counts over the committed jobs, after [`Self::verify_parts`] (the curves and signals row
    /// counts come from the manifest, so their files are checked to hold them).
    pub fn summary(&self) -> Result<Summary> {
        self.verify_parts()?;
        let mut s = Summary {
            curve_rows: self.manifest.rows(Table::Curves),
            signal_rows: self.manifest.rows(Table::Signals),
            ..Summary::default()
        };
        for row in self.jobs() {
            s.add(&row?);
        }
        Ok(s)
    }
}

/// Records of one table across all committed parts.
pub struct TableRows<T: TableRow> {
    paths: VecDeque<PathBuf>,
    current: Option<PartRows<T>>,
    schemas: TableSchemas,
}

impl<T: TableRow> Iterator for TableRows<T> {
    type Item = Result<T>;

    fn next(&mut self) -> Option<Result<T>> {
        loop {
            if let Some(cur) = self.current.as_mut() {
                match cur.next() {
                    Some(item) => return Some(item),
                    None => self.current = None,
                }
            }
            let path = self.paths.pop_front()?;
            match PartRows::open(path, &self.schemas, 8192) {
                Ok(rows) => self.current = Some(rows),
                Err(e) => {
                    self.paths.clear();
                    return Some(Err(e));
                }
            }
        }
    }
}

/// Counts over a folder's committed jobs.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Summary {
    /// Committed jobs.
    pub jobs: u64,
    /// Jobs that reached the tolerance.
    pub converged: u64,
    /// Jobs whose divergence rule fired.
    pub diverged: u64,
    /// Jobs that failed (their `error` column is set).
    pub failed: u64,
    /// Jobs that neither converged, diverged nor failed (e.g. ran out of trials).
    pub undecided: u64,
    /// Jobs per termination reason.
    pub by_termination: BTreeMap<String, u64>,
    /// Jobs where the theorem's sufficient condition holds.
    pub theorem_holds: u64,
    /// Jobs where it does not hold.
    pub theorem_fails: u64,
    /// Jobs where it could not be evaluated.
    pub theorem_unknown: u64,
    /// Jobs with at least one violation of the inequality with the re-derived rho_bar.
    pub jobs_with_violations: u64,
    /// Total violations with the re-derived rho_bar.
    pub violations: u64,
    /// Jobs with at least one violation with the paper's rho_bar.
    pub jobs_with_violations_paper: u64,
    /// Total violations with the paper's rho_bar.
    pub violations_paper: u64,
    /// Committed rows of `curves`.
    pub curve_rows: u64,
    /// Committed rows of `signals`.
    pub signal_rows: u64,
}

impl Summary {
    /// Count one job.
    pub fn add(&mut self, row: &JobRow) {
        self.jobs += 1;
        if row.error.is_some() {
            self.failed += 1;
        } else if row.converged {
            self.converged += 1;
        } else if row.diverged {
            self.diverged += 1;
        } else {
            self.undecided += 1;
        }
        *self
            .by_termination
            .entry(row.termination.clone())
            .or_default() += 1;
        match row.theorem_holds {
            Some(true) => self.theorem_holds += 1,
            Some(false) => self.theorem_fails += 1,
            None => self.theorem_unknown += 1,
        }
        let v = u64::from(row.violations.unwrap_or(0));
        self.violations += v;
        self.jobs_with_violations += u64::from(v > 0);
        let vp = u64::from(row.violations_paper.unwrap_or(0));
        self.violations_paper += vp;
        self.jobs_with_violations_paper += u64::from(vp > 0);
    }
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let pct = |n: u64| {
            if self.jobs == 0 {
                0.0
            } else {
                100.0 * n as f64 / self.jobs as f64
            }
        };
        writeln!(
            f,
            "{} jobs: {} converged, {} diverged, {} failed, {} undecided",
            self.jobs, self.converged, self.diverged, self.failed, self.undecided
        )?;
        let terms: Vec<String> = self
            .by_termination
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        writeln!(f, "termination: {}", terms.join(", "))?;
        writeln!(
            f,
            "theorem condition holds for {} jobs ({:.1}%), fails for {}, unknown for {}",
            self.theorem_holds,
            pct(self.theorem_holds),
            self.theorem_fails,
            self.theorem_unknown
        )?;
        writeln!(
            f,
            "violations: rho_bar {} in {} jobs, rho_bar_paper {} in {} jobs",
            self.violations,
            self.jobs_with_violations,
            self.violations_paper,
            self.jobs_with_violations_paper
        )?;
        write!(
            f,
            "curves: {} rows, signals: {} rows",
            self.curve_rows, self.signal_rows
        )
    }
}

/// What [`compact`] did.
#[derive(Debug, Clone, Default)]
pub struct CompactReport {
    /// Part files per table before (jobs, curves, signals).
    pub files_before: [usize; 3],
    /// Part files per table after.
    pub files_after: [usize; 3],
    /// Bytes of part files before.
    pub bytes_before: u64,
    /// Bytes of part files after.
    pub bytes_after: u64,
    /// Crash leftovers cleaned up first.
    pub recovery: Recovery,
}

/// Hold every writer's lock of `dir` (refused with [`StoreError::LockHeld`] while any writer runs) and
/// bring every namespace to its committed state: crash leftovers of all writers removed, committed parts
/// rolled forward, and files no live manifest lists deleted from the table folders (after this, the table
/// folders hold exactly the committed parts). Returns the locks (held until dropped) and what was done.
fn lock_and_recover_all(dir: &Path, tool_version: &str) -> Result<(Vec<FolderLock>, Recovery)> {
    read_committed(dir)?;
    let mut locks = vec![FolderLock::acquire_writer(dir, MAIN_WRITER, tool_version)?.0];
    for id in known_writers(dir)? {
        if id != MAIN_WRITER {
            locks.push(FolderLock::acquire_writer(dir, &id, tool_version)?.0);
        }
    }
    let (live, union) = read_committed(dir)?;
    let mut rec = Recovery::default();
    for id in known_writers(dir)? {
        let own = live
            .iter()
            .find(|(w, _)| *w == id)
            .map(|(_, m)| m.clone())
            .unwrap_or_else(|| {
                let mut m = union.clone();
                m.jobs_parts.clear();
                m.curves_parts.clear();
                m.signals_parts.clear();
                m
            });
        let r = recover(dir, &id, &own, &union)?;
        rec.removed.extend(r.removed);
        rec.rolled_forward.extend(r.rolled_forward);
        rec.warnings.extend(r.warnings);
        if id != MAIN_WRITER && !live.iter().any(|(w, _)| *w == id) {
            // A writer with nothing committed: its (now empty) staging folder goes too.
            let _ = std::fs::remove_dir(writer_staging_dir(dir, &id));
        }
    }
    rec.removed.extend(remove_unlisted_parts(dir, &union)?);
    Ok((locks, rec))
}

/// Clean up a results folder that no writer is using: every writer's crash leftovers go and the table
/// folders end up holding exactly the committed part files (what `ilc-sweep collect` does before it
/// declares a folder complete). Refused with [`StoreError::LockHeld`] while any writer runs.
pub fn recover_all(dir: impl AsRef<Path>, tool_version: &str) -> Result<Recovery> {
    Ok(lock_and_recover_all(dir.as_ref(), tool_version)?.1)
}

/// Merge all committed part files of every writer and every table of `dir` into the `main` namespace, in
/// as few files as [`WriterOptions::target_part_rows`] allows, each sorted by (job key, trial), under every
/// writer's lock (refused with [`StoreError::LockHeld`] while any writer runs). First one commit of `main`'s
/// manifest adopts the other writers' parts (recording them as absorbed, so their manifests no longer
/// count), then each table is merged with an atomic manifest replacement; a crash at any point leaves the
/// folder readable, with nothing lost or doubled once it is next opened.
pub fn compact(
    dir: impl AsRef<Path>,
    tool_version: &str,
    options: &WriterOptions,
) -> Result<CompactReport> {
    let dir = dir.as_ref();
    let (_locks, recovery) = lock_and_recover_all(dir, tool_version)?;
    let (live, _) = read_committed(dir)?;
    let mut manifest = match live.iter().find(|(id, _)| id == MAIN_WRITER) {
        Some((_, m)) => m.clone(),
        None => {
            let (_, first) = &live[0];
            let mut m = first.clone();
            m.generation = 0;
            m.next_part = 1;
            m.committed_jobs = 0;
            m.jobs_parts.clear();
            m.curves_parts.clear();
            m.signals_parts.clear();
            m.absorbed.clear();
            m
        }
    };
    let mut report = CompactReport {
        recovery,
        ..CompactReport::default()
    };
    let others: Vec<&(String, Manifest)> =
        live.iter().filter(|(id, _)| id != MAIN_WRITER).collect();
    if !others.is_empty() {
        for (id, m) in &others {
            crate::manifest::check_same_study(dir, (id, m), (MAIN_WRITER, &manifest))?;
            manifest.committed_jobs += m.committed_jobs;
            for table in Table::ALL {
                manifest
                    .parts_mut(table)
                    .extend(m.parts(table).iter().cloned());
            }
            manifest.absorbed.insert(
                id.clone(),
                Absorbed {
                    generation: m.generation,
                    next_part: m.next_part,
                },
            );
        }
        manifest.generation += 1;
        write_manifest(dir, MAIN_WRITER, &manifest)?;
        for (id, _) in &others {
            remove_writer_manifest(dir, id)?;
            let _ = std::fs::remove_dir(writer_staging_dir(dir, id));
        }
    }
    let bytes = |m: &Manifest| {
        Table::ALL
            .iter()
            .flat_map(|t| m.parts(*t))
            .map(|p| p.bytes)
            .sum::<u64>()
    };
    report.bytes_before = bytes(&manifest);
    let ctx = WriteCtx {
        schemas: TableSchemas::new(manifest.norms.clone(), manifest.signals),
        format: options.format.clone(),
        meta: FileMeta {
            study_text: manifest.study_text.clone(),
            study_hash: manifest.study_hash.clone(),
            tool_version: tool_version.to_string(),
        },
        batch_rows: options.batch_rows.max(1),
        writer: MAIN_WRITER.to_string(),
    };
    let work: Vec<_> = Table::ALL
        .into_iter()
        .map(|table| (table, manifest.parts(table).to_vec()))
        .collect();
    for (i, (_, victims)) in work.iter().enumerate() {
        report.files_before[i] = victims.len();
    }
    merge_tables(dir, &ctx, &mut manifest, &work, options.target_part_rows)?;
    for (i, table) in Table::ALL.into_iter().enumerate() {
        report.files_after[i] = manifest.parts(table).len();
    }
    report.bytes_after = bytes(&manifest);
    Ok(report)
}
