//! The results-folder writer: open (create, resume or start fresh) under the folder lock, take finished
//! jobs, and commit them durably.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::error::{io_err, Result, StoreError};
use crate::folder::{
    classify, known_writers, load_keys, recover_leaving, remove_files, unlisted_files, FolderKind,
    Recovery,
};
use crate::key::{job_key_hex, JobKey};
use crate::layout::{
    fsync_dir, part_owner, validate_writer_id, writer_staging_dir, MAIN_WRITER, MANIFEST_DIR,
};
use crate::lock::{FolderLock, LockInfo};
use crate::manifest::{
    manifest_writers, read_live_manifests, read_writer_manifest, remove_writer_manifest,
    union_manifest, write_manifest, Manifest, PartEntry,
};
use crate::merge::{merge_tables, tiered_victims};
use crate::part::{FileMeta, PartFormat};
use crate::record::{CurveRows, JobRecord, JobRow, SignalRows};
use crate::rows::TableRow;
use crate::schema::{NormSet, SignalLayout, Table, TableSchemas, SCHEMA_VERSION};
use crate::sink::{discard, plan_part, publish, sync_staging, write_planned, WriteCtx};

/// What a run writes: the study (canonical text and its hash, both from ilc-study), the tool version, and
/// the study's table layout.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultsSpec {
    /// Canonical study text (stored in the manifest and in every part file's footer).
    pub study_text: String,
    /// Hash of the canonical text; a folder only resumes a study with the same hash.
    pub study_hash: String,
    /// Version of the tool writing (e.g. the CLI's `CARGO_PKG_VERSION`).
    pub tool_version: String,
    /// Recorded norms.
    pub norms: NormSet,
    /// Signal channels.
    pub signals: SignalLayout,
}

/// How to treat a folder that already holds results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OpenMode {
    /// Keep committed jobs and add to them (the study hash must match).
    #[default]
    Resume,
    /// Discard previous results (only in a recognisable results folder) and start over (the old
    /// parts are removed while the run starts; see [`ResultsWriter::open_as`]).
    Fresh,
}

/// Tuning of the writer. Defaults suit real studies; tests use small values.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Part-file encoding (row-group size, zstd level).
    pub format: PartFormat,
    /// Rows per encoded Arrow batch.
    pub batch_rows: usize,
    /// Commit on its own once any table has this many uncommitted rows (bounds memory whatever the engine's
    /// commit interval). The default is [`WriterOptions::target_part_rows`], so a `curves` or `signals`
    /// part written by an automatic commit is already final-sized and never rewritten by a merge.
    pub auto_commit_rows: usize,
    /// Also commit on its own once this many jobs are uncommitted: a `jobs` row is held as a
    /// [`JobRow`] of several hundred bytes, so jobs get a lower bound than the narrow curve and
    /// signal rows (the default, 262,144, keeps a million-job summary study well under 1 GiB).
    pub auto_commit_jobs: usize,
    /// Part files at or above this many rows are final; smaller ones get merged.
    pub target_part_rows: u64,
    /// Merge small part files of one size tier once there are this many (tiered merging keeps the file
    /// count logarithmic in the number of commits).
    pub merge_fan_in: usize,
    /// Threads that encode a commit's row groups (0: one per core). The files are the same
    /// whatever the count.
    pub encode_threads: usize,
}

impl Default for WriterOptions {
    fn default() -> Self {
        let target_part_rows = 1_000_000;
        Self {
            // About 24 MB of pending curve values at three norms, 56 MB of SISO signal rows.
            auto_commit_rows: target_part_rows as usize,
            auto_commit_jobs: 262_144,
            format: PartFormat::default(),
            batch_rows: 8192,
            target_part_rows,
            merge_fan_in: 16,
            encode_threads: 0,
        }
    }
}

impl WriterOptions {
    /// Parts below this many rows (the target over the fan-in) are merged by
    /// [`ResultsWriter::finish`]. Fewer than the fan-in of them are left per size tier, so a
    /// finish rewrites fewer than [`WriterOptions::target_part_rows`] rows of a table.
    pub fn finish_merge_rows(&self) -> u64 {
        self.target_part_rows / self.merge_fan_in.max(2) as u64
    }
}

/// What opening a folder found and did.
#[derive(Debug, Clone, Default)]
pub struct OpenReport {
    /// The folder held no results before (new, or empty).
    pub created: bool,
    /// Jobs already committed (the engine skips them).
    pub resumed_jobs: u64,
    /// Jobs discarded by [`OpenMode::Fresh`].
    pub discarded_jobs: u64,
    /// Crash leftovers cleaned up and committed parts rolled forward.
    pub recovery: Recovery,
    /// A stale lock taken over (its holder is no longer running).
    pub took_over_lock: Option<LockInfo>,
    /// Non-fatal observations (tool version changed, duplicate keys found).
    pub warnings: Vec<String>,
}

/// What a commit did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CommitReport {
    /// Jobs committed by this call.
    pub jobs: u64,
    /// Part files written by this call (merged files included).
    pub parts_written: usize,
    /// Total committed jobs afterwards.
    pub committed_jobs: u64,
}

/// Writes one results folder; holds its lock for its whole life.
///
/// Push finished jobs with [`ResultsWriter::push`]; [`ResultsWriter::commit`] makes everything pushed
/// durable (the engine calls it every few seconds and on SIGINT/SIGTERM); [`ResultsWriter::finish`]
/// commits, tidies small parts and releases the lock. Dropping the writer releases the lock but does not
/// commit: uncommitted jobs are simply absent on the next open, and get re-run.
#[derive(Debug)]
pub struct ResultsWriter {
    dir: PathBuf,
    ctx: WriteCtx,
    options: WriterOptions,
    manifest: Manifest,
    committed: HashSet<JobKey>,
    pending_keys: HashSet<JobKey>,
    jobs: Vec<JobRow>,
    curves: Vec<CurveRows>,
    signals: Vec<SignalRows>,
    pending_rows: [usize; 3],
    /// The removal of a fresh start's old parts, still running (see [`Self::open_as`]); waited for
    /// before anything is written to the folder, and before the lock is released.
    removing: Option<Removal>,
    lock: FolderLock,
}

/// What a commit does with the rows it made durable.
#[derive(Debug, Clone, Copy)]
enum Rows {
    /// Free them on a thread of their own ([`drop_elsewhere`]).
    Free,
    /// Leave them to the process's exit, which follows ([`ResultsWriter::finish_before_exit`]).
    LeaveToExit,
}

/// Files being removed on a thread of their own.
type Removal = std::thread::JoinHandle<Result<()>>;

/// Removes `files` on a thread of its own (here, when no thread can be started).
fn remove_in_background(files: Vec<PathBuf>) -> Result<Option<Removal>> {
    let spawned = std::thread::Builder::new()
        .name("ilc-store-remove".into())
        .spawn({
            let files = files.clone();
            move || remove_all(&files)
        });
    match spawned {
        Ok(handle) => Ok(Some(handle)),
        Err(_) => remove_all(&files).map(|()| None),
    }
}

/// [`remove_files`], held back in tests by their gate.
fn remove_all(files: &[PathBuf]) -> Result<()> {
    #[cfg(test)]
    tests::removal_gate();
    remove_files(files)
}

impl Drop for ResultsWriter {
    /// Waits for a fresh start's old parts to be removed before the lock goes.
    fn drop(&mut self) {
        let _ = self.settle_removal();
    }
}

impl ResultsWriter {
    /// Open results folder `dir` for writing as the `main` writer (an unsharded run); see
    /// [`ResultsWriter::open_as`].
    pub fn open(
        dir: impl AsRef<Path>,
        spec: ResultsSpec,
        mode: OpenMode,
        options: WriterOptions,
    ) -> Result<(Self, OpenReport)> {
        Self::open_as(dir, spec, mode, options, MAIN_WRITER)
    }

    /// Open results folder `dir` for writing as writer `writer` (creating the folder if needed). Writers
    /// with different ids can write one folder at the same time (one per shard: [`crate::layout::shard_writer_id`]); each
    /// has its own manifest, lock, staging folder and part-file names.
    ///
    /// - A folder that exists, is not empty and has no ilc-sweep manifest is refused
    ///   ([`StoreError::NotAResultsFolder`]) in every mode; nothing in it is touched.
    /// - The writer's lock is taken first; a live holder is [`StoreError::LockHeld`], a dead one is taken
    ///   over.
    /// - [`OpenMode::Resume`]: every writer's manifest must record this study ([`StoreError::StudyMismatch`]
    ///   otherwise); the committed keys of *all* writers are loaded for [`ResultsWriter::is_committed`], so
    ///   a shard rerun under another shard count skips whatever any writer committed.
    /// - [`OpenMode::Fresh`] (only for `main`: [`StoreError::FreshNeedsMainWriter`] otherwise): takes every
    ///   other writer's lock too (refused while any is live), deletes their manifests, commits an empty
    ///   `main` manifest, then deletes every old part: the other writers' at once, `main`'s own on a
    ///   thread of their own, which the first commit (and the writer's drop) waits for before it writes
    ///   anything, so a big previous result does not hold up the run's start.
    /// - In both modes leftovers of this writer's crash are cleaned up (never read) and its committed parts
    ///   caught between commit and rename are rolled forward; other writers' files are left alone.
    pub fn open_as(
        dir: impl AsRef<Path>,
        spec: ResultsSpec,
        mode: OpenMode,
        options: WriterOptions,
        writer: &str,
    ) -> Result<(Self, OpenReport)> {
        validate_writer_id(writer)?;
        let dir = dir.as_ref().to_path_buf();
        if mode == OpenMode::Fresh && writer != MAIN_WRITER {
            return Err(StoreError::FreshNeedsMainWriter {
                dir,
                id: writer.to_string(),
            });
        }
        match classify(&dir)? {
            FolderKind::Foreign(entry) => return Err(StoreError::NotAResultsFolder { dir, entry }),
            FolderKind::Missing => std::fs::create_dir_all(&dir).map_err(io_err("create", &dir))?,
            FolderKind::Empty | FolderKind::Results => {}
        }
        let (lock, took_over_lock) = FolderLock::acquire_writer(&dir, writer, &spec.tool_version)?;
        let kind = classify(&dir)?;
        if let FolderKind::Foreign(entry) = kind {
            return Err(StoreError::NotAResultsFolder { dir, entry });
        }
        let mut report = OpenReport {
            took_over_lock,
            ..OpenReport::default()
        };
        // This writer's unlisted old parts that a fresh start removes in the background.
        let mut old_parts: Vec<PathBuf> = Vec::new();
        let empty = || {
            Manifest::empty(
                &spec.study_hash,
                &spec.study_text,
                &spec.tool_version,
                spec.norms.clone(),
                spec.signals,
            )
        };
        let manifest = match mode {
            OpenMode::Fresh => {
                // Hold every other writer's lock while their results are discarded.
                let mut others = Vec::new();
                for id in known_writers(&dir)? {
                    if id != MAIN_WRITER {
                        others.push(FolderLock::acquire_writer(&dir, &id, &spec.tool_version)?.0);
                    }
                }
                let previous = match read_live_manifests(&dir) {
                    Ok(live) => live,
                    Err(StoreError::CorruptManifest { .. }) => Vec::new(),
                    Err(e) => return Err(e),
                };
                report.created = previous.is_empty();
                report.discarded_jobs = previous.iter().map(|(_, m)| m.committed_jobs).sum();
                let main_prev = read_writer_manifest(&dir, MAIN_WRITER).ok().flatten();
                for id in manifest_writers(&dir)? {
                    if id != MAIN_WRITER {
                        remove_writer_manifest(&dir, &id)?;
                    }
                }
                if dir.join(MANIFEST_DIR).is_dir() {
                    fsync_dir(&dir.join(MANIFEST_DIR))?;
                }
                let mut m = empty();
                if let Some(p) = main_prev {
                    m.generation = p.generation + 1;
                    m.next_part = p.next_part;
                }
                write_manifest(&dir, MAIN_WRITER, &m)?;
                // Every old part of every namespace is now unlisted. Other writers' parts are
                // removed now, under their locks; this writer's own (and stray files) on a thread
                // of their own while the run starts (bench-e3: 8 ms, most of it the kernel
                // evicting the old 12 MB curves part's pages). Nothing lists them any more, and
                // the first commit waits for their removal before it writes anything, so no
                // reader ever finds old and new parts side by side; a crash meanwhile leaves
                // them to the next open's recovery (unlisted files of this namespace).
                let (now, later): (Vec<PathBuf>, Vec<PathBuf>) =
                    unlisted_files(&dir, &m)?.into_iter().partition(|path| {
                        let name = path.file_name().map(|n| n.to_string_lossy());
                        matches!(name.as_deref().and_then(part_owner), Some(o) if o != MAIN_WRITER)
                    });
                remove_files(&now)?;
                old_parts = later;
                for id in known_writers(&dir)? {
                    if id != MAIN_WRITER {
                        let sdir = writer_staging_dir(&dir, &id);
                        if sdir.exists() {
                            std::fs::remove_dir_all(&sdir).map_err(io_err("remove", &sdir))?;
                        }
                    }
                }
                drop(others);
                m
            }
            OpenMode::Resume => {
                let live = read_live_manifests(&dir)?;
                for (id, m) in &live {
                    check_resumable(&dir, m, &spec).map_err(|e| match e {
                        // Name the writer whose results differ when it is not this one.
                        StoreError::StudyMismatch { .. } if id != writer => {
                            StoreError::WritersDisagree {
                                dir: dir.clone(),
                                writer: id.clone(),
                                other: writer.to_string(),
                                what: "study hash",
                                values: Box::new((m.study_hash.clone(), spec.study_hash.clone())),
                            }
                        }
                        e => e,
                    })?;
                }
                match live.iter().find(|(id, _)| id == writer) {
                    Some((_, m)) => {
                        if m.tool_version != spec.tool_version {
                            report.warnings.push(format!(
                                "resuming results written by ilc-sweep {} with {}",
                                m.tool_version, spec.tool_version
                            ));
                        }
                        m.clone()
                    }
                    None => {
                        report.created = live.is_empty();
                        let mut m = empty();
                        // Continue after a manifest of this id absorbed by compaction (or left on disk).
                        let main = live
                            .iter()
                            .find(|(id, _)| id == MAIN_WRITER)
                            .map(|(_, m)| m);
                        if let Some(a) = main.and_then(|m| m.absorbed.get(writer)) {
                            m.generation = a.generation + 1;
                            m.next_part = a.next_part;
                        }
                        if let Ok(Some(old)) = read_writer_manifest(&dir, writer) {
                            m.generation = m.generation.max(old.generation + 1);
                            m.next_part = m.next_part.max(old.next_part);
                        }
                        write_manifest(&dir, writer, &m)?;
                        m
                    }
                }
            }
        };
        let live = read_live_manifests(&dir)?;
        let all = union_manifest(&dir, &live)?.unwrap_or_else(|| manifest.clone());
        let leave: HashSet<PathBuf> = old_parts.iter().cloned().collect();
        report.recovery = recover_leaving(&dir, writer, &manifest, &all, &leave)?;
        report.recovery.removed.extend(old_parts.iter().cloned());
        let removing = if old_parts.is_empty() {
            None
        } else {
            remove_in_background(old_parts)?
        };
        let schemas = TableSchemas::new(spec.norms.clone(), spec.signals);
        let (committed, duplicates) = load_keys(&dir, &all, &schemas)?;
        if duplicates > 0 {
            report.warnings.push(format!(
                "{duplicates} committed job keys occur more than once in {}",
                dir.join("jobs").display()
            ));
        }
        report.resumed_jobs = committed.len() as u64;
        let ctx = WriteCtx {
            schemas,
            format: options.format.clone(),
            meta: FileMeta {
                study_text: spec.study_text,
                study_hash: spec.study_hash,
                tool_version: spec.tool_version,
            },
            batch_rows: options.batch_rows.max(1),
            writer: writer.to_string(),
        };
        let writer = Self {
            dir,
            ctx,
            options,
            manifest,
            committed,
            pending_keys: HashSet::new(),
            jobs: Vec::new(),
            curves: Vec::new(),
            signals: Vec::new(),
            pending_rows: [0; 3],
            removing,
            lock,
        };
        Ok((writer, report))
    }

    /// This writer's id (`main`, `shard-3-of-8`).
    pub fn writer_id(&self) -> &str {
        &self.ctx.writer
    }

    /// The results folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// What this writer's lock file records (pid, host, start time).
    pub fn lock_info(&self) -> &LockInfo {
        self.lock.info()
    }

    /// The study's table schemas.
    pub fn schemas(&self) -> &TableSchemas {
        &self.ctx.schemas
    }

    /// This writer's current (last committed) manifest (its own parts only).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Keys of all committed jobs: of every writer when this one was opened, and of this writer's commits
    /// since.
    pub fn committed_keys(&self) -> &HashSet<JobKey> {
        &self.committed
    }

    /// Whether job `key` is committed (the engine skips such jobs).
    pub fn is_committed(&self, key: JobKey) -> bool {
        self.committed.contains(&key)
    }

    /// Jobs pushed but not yet committed.
    pub fn pending_jobs(&self) -> usize {
        self.jobs.len()
    }

    /// Waits for the removal of a fresh start's old parts; its error, if it failed.
    fn settle_removal(&mut self) -> Result<()> {
        match self.removing.take() {
            None => Ok(()),
            Some(handle) => handle.join().unwrap_or_else(|_| {
                Err(StoreError::Internal {
                    what: "removing the previous results' parts panicked".to_string(),
                })
            }),
        }
    }

    /// Make room for `jobs` more jobs before the next commit (at most
    /// [`WriterOptions::auto_commit_jobs`]): the pending rows and keys are then allocated once
    /// instead of grown, and copied, as the jobs arrive. Only a hint: pushing more is fine.
    pub fn reserve(&mut self, jobs: usize) {
        let jobs = jobs
            .min(self.options.auto_commit_jobs.max(1))
            .saturating_sub(self.jobs.len());
        self.jobs.reserve(jobs);
        self.pending_keys.reserve(jobs);
    }

    /// Add a finished job (its rows in all tables). Commits by itself when the uncommitted rows of any table
    /// reach [`WriterOptions::auto_commit_rows`] or the uncommitted jobs [`WriterOptions::auto_commit_jobs`]. A key already committed or pending is
    /// [`StoreError::DuplicateJob`]; a record not matching the layout is [`StoreError::InvalidRow`].
    pub fn push(&mut self, record: JobRecord) -> Result<()> {
        record.validate(&self.ctx.schemas)?;
        let key = record.job.job_key;
        if self.committed.contains(&key) || !self.pending_keys.insert(key) {
            return Err(StoreError::DuplicateJob {
                job_key: job_key_hex(key),
            });
        }
        self.pending_rows[0] += 1;
        self.jobs.push(record.job);
        if let Some(curve) = record.curve {
            self.pending_rows[1] += curve.row_count();
            self.curves.push(curve);
        }
        for s in record.signals {
            self.pending_rows[2] += s.row_count();
            self.signals.push(s);
        }
        if self.jobs.len() >= self.options.auto_commit_jobs.max(1)
            || self
                .pending_rows
                .iter()
                .any(|&r| r >= self.options.auto_commit_rows.max(1))
        {
            self.commit()?;
        }
        Ok(())
    }

    /// Make every pushed job durable: write one part file per table (sorted by key, then trial) under a
    /// temporary name, fsync, commit a new manifest (the atomic commit point), rename the parts into place,
    /// then merge small parts if a size tier is full. If it fails before the manifest is replaced, nothing
    /// is committed and the pushed jobs stay pending (a later commit retries them). An error after the
    /// commit point (moving parts into place, merging) is returned too, but the jobs are committed
    /// ([`ResultsWriter::is_committed`] says so) and the next open finishes the move.
    pub fn commit(&mut self) -> Result<CommitReport> {
        self.commit_rows(Rows::Free)
    }

    /// [`Self::commit`], whose committed rows are then freed or left to the process's exit.
    fn commit_rows(&mut self, rows_after: Rows) -> Result<CommitReport> {
        self.settle_removal()?;
        let mut report = CommitReport {
            committed_jobs: self.committed.len() as u64,
            ..CommitReport::default()
        };
        if self.jobs.is_empty() {
            return Ok(report);
        }
        // Keys are unique (push refuses repeats), so any sort gives the same order. A job row is
        // hundreds of bytes: sorting (key, index) pairs and then moving each row once is several
        // times faster than moving the rows through the sort.
        self.jobs.sort_by_cached_key(|r| r.job_key);
        self.curves.sort_unstable_by_key(|c| c.job_key);
        self.signals.sort_unstable_by_key(|s| (s.job_key, s.trial));
        let mut next_part = self.manifest.next_part;
        let threads = match self.options.encode_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        let (ctx, dir) = (&self.ctx, self.dir.as_path());
        // Planning creates the files; a failure drops (and so removes) those already planned.
        let planned = [
            plan_part(ctx, dir, &mut next_part, &self.jobs)?,
            plan_part(ctx, dir, &mut next_part, &self.curves)?,
            plan_part(ctx, dir, &mut next_part, &self.signals)?,
        ];
        let staged = write_planned(ctx, dir, planned.into_iter().flatten().collect(), threads)?;
        let mut next = self.manifest.clone();
        next.generation += 1;
        next.next_part = next_part;
        next.committed_jobs += self.jobs.len() as u64;
        next.tool_version = self.ctx.meta.tool_version.clone();
        for s in &staged {
            next.parts_mut(s.table).push(s.entry.clone());
        }
        if let Err(e) = sync_staging(&self.dir, &self.ctx.writer)
            .and_then(|()| write_manifest(&self.dir, &self.ctx.writer, &next))
        {
            discard(&staged);
            return Err(e);
        }
        // Committed: from here on the jobs are durable whatever happens.
        self.manifest = next;
        report.jobs = self.jobs.len() as u64;
        report.parts_written = staged.len();
        if self.committed.is_empty() {
            // A fresh folder's first commit (often a run's only one): the pending set becomes the
            // committed one, instead of 10^4-10^6 keys hashed again after the commit point.
            std::mem::swap(&mut self.committed, &mut self.pending_keys);
            // Room for a commit of the same size, as the drained set had.
            self.pending_keys.reserve(self.committed.len());
        } else {
            self.committed.extend(self.pending_keys.drain());
        }
        // Fresh vectors, not ones of this commit's size: those would hold a second commit's
        // worth of memory while the rows are freed (measured: 370 -> 480 MiB peak on
        // benches/memory_1m.sh, for no gain in its time).
        let rows = (
            std::mem::take(&mut self.jobs),
            std::mem::take(&mut self.curves),
            std::mem::take(&mut self.signals),
        );
        match rows_after {
            Rows::Free => drop_elsewhere(rows),
            Rows::LeaveToExit => std::mem::forget(rows),
        }
        self.pending_rows = [0; 3];
        report.committed_jobs = self.committed.len() as u64;
        publish(&staged)?;
        let work: Vec<_> = Table::ALL
            .into_iter()
            .map(|table| {
                let victims = tiered_victims(
                    &self.manifest,
                    table,
                    self.options.merge_fan_in,
                    self.options.target_part_rows,
                );
                (table, victims)
            })
            .filter(|(_, victims)| !victims.is_empty())
            .collect();
        report.parts_written += self.merge(&work)?;
        Ok(report)
    }

    /// Merge each table's listed parts (see [`merge_tables`]); returns the files written.
    fn merge(&mut self, work: &[(Table, Vec<PartEntry>)]) -> Result<usize> {
        let split_rows = self.options.target_part_rows;
        merge_tables(&self.dir, &self.ctx, &mut self.manifest, work, split_rows)
    }

    /// Commit, merge each table's smallest parts (below [`WriterOptions::finish_merge_rows`])
    /// into one, and release the lock. Returns the final manifest.
    ///
    /// Parts at or above that size stay as they are: below the target there are fewer than
    /// [`WriterOptions::merge_fan_in`] of them per size tier (a full tier is merged during the
    /// run), and rewriting them would give readers a few files fewer for up to fan-in times the
    /// target's rows of work after the last job (a million-job sweep spent 1.5-2.2 s so).
    /// `compact` merges everything.
    pub fn finish(mut self) -> Result<Manifest> {
        self.finish_commit(Rows::Free)
    }

    /// [`Self::finish`] for a process that exits next (the CLI's `run`): the last commit's rows
    /// are left for the exit to reclaim instead of being freed. Freeing them (on a thread of their
    /// own) while the process printed its summary and exited delayed the exit: bench-e3's last
    /// manifest write to exit took 2.4-7.9 ms (10 runs), against 1.8-2.3 ms without. Everything
    /// is committed exactly as by [`Self::finish`].
    pub fn finish_before_exit(mut self) -> Result<Manifest> {
        self.finish_commit(Rows::LeaveToExit)
    }

    /// The last commit and the merge of the smallest parts (see [`Self::finish`]).
    fn finish_commit(&mut self, rows_after: Rows) -> Result<Manifest> {
        self.commit_rows(rows_after)?;
        let below = self.options.finish_merge_rows();
        let work: Vec<_> = Table::ALL
            .into_iter()
            .map(|table| {
                let small: Vec<_> = self
                    .manifest
                    .parts(table)
                    .iter()
                    .filter(|p| p.rows < below)
                    .cloned()
                    .collect();
                (table, small)
            })
            .filter(|(_, small)| small.len() >= 2)
            .collect();
        self.merge(&work)?;
        if self.ctx.writer != MAIN_WRITER {
            // Only removed when empty; the next open recreates it.
            let _ = std::fs::remove_dir(writer_staging_dir(&self.dir, &self.ctx.writer));
        }
        Ok(self.manifest.clone())
    }
}

/// Refuse to resume a folder written for another study or layout.
fn check_resumable(dir: &Path, m: &Manifest, spec: &ResultsSpec) -> Result<()> {
    if m.schema_version != SCHEMA_VERSION {
        return Err(StoreError::SchemaVersion {
            dir: dir.to_path_buf(),
            found: m.schema_version,
            supported: SCHEMA_VERSION,
        });
    }
    if m.study_hash != spec.study_hash {
        return Err(StoreError::StudyMismatch {
            dir: dir.to_path_buf(),
            existing: m.study_hash.clone(),
            requested: spec.study_hash.clone(),
        });
    }
    if m.norms != spec.norms {
        return Err(StoreError::SpecMismatch {
            dir: dir.to_path_buf(),
            what: "recorded norms",
            existing: m.norms.names().join(","),
            requested: spec.norms.names().join(","),
        });
    }
    if m.signals != spec.signals {
        return Err(StoreError::SpecMismatch {
            dir: dir.to_path_buf(),
            what: "signal channels (outputs, inputs)",
            existing: format!("({}, {})", m.signals.outputs, m.signals.inputs),
            requested: format!("({}, {})", spec.signals.outputs, spec.signals.inputs),
        });
    }
    Ok(())
}

/// Drops a commit's rows on a thread of its own. Freeing them (a few allocations per job, so
/// hundreds of thousands in a large commit) took milliseconds of the committing thread, which the
/// run waited for; at the end of a run the process may exit before they are freed at all. If no
/// thread can be started, the failed spawn drops them here.
fn drop_elsewhere<T: Send + 'static>(rows: T) {
    let _ = std::thread::Builder::new()
        .name("ilc-store-drop".into())
        .spawn(move || drop(rows));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::table_dir;
    use crate::record::JobRow;
    use crate::schema::NormSet;
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Duration;

    /// A gate: whether it is open, and the condition its waiters wait on.
    type Gate = Arc<(Mutex<bool>, Condvar)>;

    /// While set and closed, background removals wait until a test's `Opener` opens it (a test's
    /// seam; `None` lets them go).
    static GATE: Mutex<Option<Gate>> = Mutex::new(None);

    pub(super) fn removal_gate() {
        let gate = GATE.lock().unwrap().clone();
        if let Some(g) = gate {
            let mut open = g.0.lock().unwrap();
            while !*open {
                open = g.1.wait(open).unwrap();
            }
        }
    }

    fn spec() -> ResultsSpec {
        ResultsSpec {
            study_text: "text".into(),
            study_hash: "hash".into(),
            tool_version: "test".into(),
            norms: NormSet::new(["l2"]).unwrap(),
            signals: crate::schema::SignalLayout {
                outputs: 1,
                inputs: 1,
            },
        }
    }

    fn record(key: JobKey) -> JobRecord {
        JobRecord {
            job: JobRow {
                job_key: key,
                final_err: vec![None],
                best_err: vec![None],
                termination: "max_trials".into(),
                ..JobRow::default()
            },
            curve: None,
            signals: Vec::new(),
        }
    }

    /// `finish_before_exit` commits what `finish` commits: the same keys and the same rows in
    /// every table, with a commit before it (whose rows are freed) and its own last commit
    /// (whose rows it leaves to the exit).
    #[test]
    fn finish_before_exit_commits_what_finish_commits() {
        let tmp = tempfile::tempdir().unwrap();
        let write = |name: &str, before_exit: bool| {
            let dir = tmp.path().join(name);
            let (mut w, _) =
                ResultsWriter::open(&dir, spec(), OpenMode::Fresh, WriterOptions::default())
                    .unwrap();
            for key in 1..=40u128 {
                let mut r = record(key * 7919);
                let mut curve = CurveRows::new(r.job.job_key);
                for t in 0..1 + key % 5 {
                    curve.push_trial(&[key as f64 / (t + 1) as f64]);
                }
                r.curve = Some(curve);
                w.push(r).unwrap();
                if key == 25 {
                    w.commit().unwrap();
                }
            }
            let manifest = if before_exit {
                w.finish_before_exit().unwrap()
            } else {
                w.finish().unwrap()
            };
            let read = crate::ResultsReader::open(&dir).unwrap();
            let jobs: Vec<JobRow> = read.jobs().map(|r| r.unwrap()).collect();
            let curves: Vec<CurveRows> = read.curves().map(|r| r.unwrap()).collect();
            (
                manifest.committed_jobs,
                read.committed_keys().unwrap(),
                jobs,
                curves,
            )
        };
        let finished = write("finish", false);
        let before_exit = write("before-exit", true);
        assert_eq!(finished.0, 40);
        assert_eq!(finished.1.len(), 40);
        let trials: u32 = finished.3.iter().map(|c| c.trials).sum();
        assert_eq!(trials, (1..=40u32).map(|k| 1 + k % 5).sum::<u32>());
        assert_eq!(finished, before_exit);
    }

    /// A fresh start removes the previous results' parts while the run goes on (they are still
    /// there after the open, with the removal held back), and its first commit waits for the
    /// removal before it writes anything.
    #[test]
    fn a_fresh_start_removes_old_parts_in_the_background_and_commits_after_them() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let open = |mode| ResultsWriter::open(&dir, spec(), mode, WriterOptions::default());
        let (mut w, _) = open(OpenMode::Fresh).unwrap();
        w.push(record(1)).unwrap();
        w.finish().unwrap();
        let old: Vec<PathBuf> = std::fs::read_dir(table_dir(&dir, Table::Jobs))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(old.len(), 1);

        /// Opens the gate when dropped, so a failed assertion ends the test instead of leaving
        /// the writer's drop waiting for the removal.
        struct Opener(Gate);
        impl Opener {
            fn open(&self) {
                *GATE.lock().unwrap_or_else(|p| p.into_inner()) = None;
                *self.0 .0.lock().unwrap_or_else(|p| p.into_inner()) = true;
                self.0 .1.notify_all();
            }
        }
        impl Drop for Opener {
            fn drop(&mut self) {
                self.open();
            }
        }
        let gate = Opener(Arc::new((Mutex::new(false), Condvar::new())));
        *GATE.lock().unwrap() = Some(Arc::clone(&gate.0));
        let (mut w, report) = open(OpenMode::Fresh).unwrap();
        assert_eq!(report.discarded_jobs, 1);
        assert!(report.recovery.removed.contains(&old[0]));
        assert!(
            old[0].exists(),
            "removed in the background, not by the open"
        );
        w.push(record(2)).unwrap();
        std::thread::scope(|s| {
            let commit = s.spawn(|| w.commit());
            std::thread::sleep(Duration::from_millis(200));
            let waited = !commit.is_finished();
            gate.open();
            commit.join().unwrap().unwrap();
            assert!(waited, "the commit waits for the removal");
        });
        assert!(!old[0].exists());
        w.finish().unwrap();
        let (w, report) = open(OpenMode::Resume).unwrap();
        assert_eq!(report.resumed_jobs, 1);
        assert!(w.is_committed(2) && !w.is_committed(1));
        drop(w);

        // A writer dropped without a commit waits for the removal too (before its lock goes).
        let old: Vec<PathBuf> = std::fs::read_dir(table_dir(&dir, Table::Jobs))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(old.len(), 1);
        let gate = Opener(Arc::new((Mutex::new(false), Condvar::new())));
        *GATE.lock().unwrap() = Some(Arc::clone(&gate.0));
        let (w, _) = open(OpenMode::Fresh).unwrap();
        std::thread::scope(|s| {
            let dropped = s.spawn(move || drop(w));
            std::thread::sleep(Duration::from_millis(200));
            let waited = !dropped.is_finished();
            gate.open();
            dropped.join().unwrap();
            assert!(waited, "the drop waits for the removal");
        });
        assert!(!old[0].exists());
    }
}
