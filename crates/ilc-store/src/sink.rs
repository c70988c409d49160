//! Writing sorted records into part files. A commit lays each table's records out as one file
//! ([`plan_part`]) and [`write_planned`] encodes the row groups of all of them on every core; a
//! merge streams rows through a [`PartSink`], which cuts them into batches at record boundaries,
//! starts a new file at a job boundary once a file is big enough, and writes each file on a
//! thread of its own. Both write under temporary names; the
//! resulting [`StagedPart`]s are complete and fsynced but not yet committed: the caller commits
//! them by writing the manifest and then publishes them (renames to their final names).

use std::collections::VecDeque;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

use arrow_array::RecordBatch;
use parquet::arrow::arrow_writer::ArrowColumnChunk;

use crate::batch_thread::BatchThread;
use crate::error::{Result, StoreError};
use crate::key::JobKey;
use crate::layout::{fsync_dir, part_name, remove_file, rename, table_dir, writer_staging_dir};
use crate::manifest::PartEntry;
use crate::part::{encode_row_group, FileMeta, PartFormat, PartWriter, RowGroupPart, SplitEncoder};
use crate::rows::TableRow;
use crate::schema::{Table, TableSchemas};

/// Everything needed to write part files of one study.
#[derive(Debug, Clone)]
pub(crate) struct WriteCtx {
    pub schemas: TableSchemas,
    pub format: PartFormat,
    pub meta: FileMeta,
    pub batch_rows: usize,
    /// The writer namespace: names the part files, the staging folder and the manifest.
    pub writer: String,
}

/// A complete, fsynced part file in the staging folder, not yet listed in the manifest.
#[derive(Debug)]
pub(crate) struct StagedPart {
    pub table: Table,
    pub entry: PartEntry,
    pub tmp: PathBuf,
    pub path: PathBuf,
}

impl StagedPart {
    /// The staged part file `name` of `table` (in `dir`'s staging folder of `ctx`'s writer),
    /// complete with `rows` rows of `jobs` jobs in `bytes` bytes.
    fn new(
        ctx: &WriteCtx,
        dir: &Path,
        table: Table,
        name: String,
        counts: (u64, u64, u64),
    ) -> Self {
        let (rows, bytes, jobs) = counts;
        Self {
            table,
            tmp: writer_staging_dir(dir, &ctx.writer).join(&name),
            path: table_dir(dir, table).join(&name),
            entry: PartEntry {
                file: name,
                rows,
                bytes,
                jobs,
                tool_version: ctx.meta.tool_version.clone(),
            },
        }
    }
}

/// Make the staged files' folder entries durable: done once before the manifest commit, so a committed
/// part can always be found after a crash.
pub(crate) fn sync_staging(dir: &Path, writer: &str) -> Result<()> {
    fsync_dir(&writer_staging_dir(dir, writer))
}

/// Move committed staged parts into their table folders. Not fsynced on purpose: the manifest already made
/// them durable, and a move lost in a crash is redone by the next open (readers look in staging meanwhile).
pub(crate) fn publish(staged: &[StagedPart]) -> Result<()> {
    for s in staged {
        rename(&s.tmp, &s.path)?;
    }
    Ok(())
}

/// Remove staged parts that will not be committed (best effort: leftovers are also removed on open).
pub(crate) fn discard(staged: &[StagedPart]) {
    for s in staged {
        let _ = remove_file(&s.tmp);
    }
}

/// A part file of a [`PartSink`], written on a thread of its own: the sink hands it each batch
/// through a short queue, so the file's encoding runs beside the gathering of the next batches
/// (a merge's reading and interleaving, about a third of its time).
struct OpenPart {
    name: String,
    tmp: PathBuf,
    jobs: u64,
    /// Rows handed to the writer.
    rows: u64,
    /// The file's writer; its result is the file's (rows, bytes).
    writer: BatchThread<(u64, u64)>,
}

impl OpenPart {
    /// Start writing `writer` (the file `tmp`, named `name`, of `table` with row groups of
    /// `row_group_rows` rows) on its own thread, which encodes half of the columns and hands the
    /// others to a helper ([`SplitEncoder`]).
    fn start(
        writer: PartWriter,
        name: String,
        tmp: PathBuf,
        table: Table,
        row_group_rows: usize,
    ) -> Result<Self> {
        let what = format!("writing part file {name}");
        let thread = BatchThread::spawn("ilc-store-part", what, move |queue| {
            let schema = writer.schema();
            let part = writer.into_row_groups()?;
            let mut encoder = SplitEncoder::new(part, schema, table, row_group_rows);
            for batch in queue {
                encoder.write(&batch)?;
            }
            encoder.finish()
        })
        .map_err(|source| {
            // The writer went down with the closure: only its file is left.
            let _ = remove_file(&tmp);
            StoreError::Io {
                op: "start a writer thread for",
                path: tmp.clone(),
                source,
            }
        })?;
        Ok(Self {
            name,
            tmp,
            jobs: 0,
            rows: 0,
            writer: thread,
        })
    }

    /// Queue `batch` for the file; an error of the writer thread is returned here or by `finish`.
    fn write(&mut self, batch: RecordBatch) -> Result<()> {
        self.rows += batch.num_rows() as u64;
        self.writer.send(batch)
    }

    /// Wait for the writer: the file's (rows, bytes) once it is complete and fsynced.
    fn finish(&mut self) -> Result<(u64, u64)> {
        self.writer.finish()
    }
}

/// What a [`PartSink`] holds between batches: records, or (for a merge) rows picked out of the
/// batches being merged. Either way the sink decides where batches and files end.
pub(crate) trait SinkBuffer {
    /// Encode the buffered records as one batch of the table's batch schema, and clear them.
    fn take_batch(&mut self, ctx: &WriteCtx) -> Result<RecordBatch>;
}

/// The buffer of a [`PartSink`] fed with decoded records: the reference the commit's and the
/// merge's files are tested against.
#[cfg(test)]
pub(crate) struct Records<T>(Vec<T>);

#[cfg(test)]
impl<T: TableRow> SinkBuffer for Records<T> {
    fn take_batch(&mut self, ctx: &WriteCtx) -> Result<RecordBatch> {
        let batch = T::encode(&ctx.schemas, &self.0)?;
        self.0.clear();
        Ok(batch)
    }
}

/// Writes records of one table, already in (job key, trial) order, into one or more part files.
/// A record is what one call between [`PartSink::begin_record`] and [`PartSink::end_record`]
/// adds to the buffer: a job's row, a job's curve rows, a trial's signal rows.
pub(crate) struct PartSink<'a, B: SinkBuffer> {
    ctx: &'a WriteCtx,
    dir: &'a Path,
    next_part: &'a mut u64,
    table: Table,
    split_rows: u64,
    /// The records since the last batch.
    pub(crate) buf: B,
    buf_records: usize,
    buf_rows: usize,
    last_key: Option<JobKey>,
    current: Option<OpenPart>,
    /// Files whose last batch is queued, still being written (a file's encoding overlaps the
    /// gathering of the next file's batches); waited for, in order, by `finish`.
    closing: Vec<OpenPart>,
    staged: Vec<StagedPart>,
}

#[cfg(test)]
impl<'a, T: TableRow> PartSink<'a, Records<T>> {
    /// A sink of `T`'s records, numbering its files from `*next_part`, starting a new file at the first
    /// job boundary after `split_rows` rows (`u64::MAX`: one file).
    pub(crate) fn new(
        ctx: &'a WriteCtx,
        dir: &'a Path,
        next_part: &'a mut u64,
        split_rows: u64,
    ) -> Self {
        PartSink::with_buffer(
            ctx,
            dir,
            next_part,
            T::TABLE,
            split_rows,
            Records(Vec::new()),
        )
    }

    /// Append a record.
    pub(crate) fn push(&mut self, row: T) -> Result<()> {
        self.begin_record(row.sort_key().0)?;
        let rows = row.row_count();
        self.buf.0.push(row);
        self.end_record(rows)
    }
}

impl<'a, B: SinkBuffer> PartSink<'a, B> {
    /// A sink of `table` buffering in `buf` (see [`PartSink::new`]).
    pub(crate) fn with_buffer(
        ctx: &'a WriteCtx,
        dir: &'a Path,
        next_part: &'a mut u64,
        table: Table,
        split_rows: u64,
        buf: B,
    ) -> Self {
        Self {
            ctx,
            dir,
            next_part,
            table,
            split_rows: split_rows.max(1),
            buf,
            buf_records: 0,
            buf_rows: 0,
            last_key: None,
            current: None,
            closing: Vec::new(),
            staged: Vec::new(),
        }
    }

    /// Start a record of job `key` (the caller then adds it to [`PartSink::buf`]): closes the file
    /// first if it is big enough and this is a new job.
    pub(crate) fn begin_record(&mut self, key: JobKey) -> Result<()> {
        let new_job = self.last_key != Some(key);
        if new_job {
            let written = self.current.as_ref().map_or(0, |c| c.rows) + self.buf_rows as u64;
            if written >= self.split_rows {
                self.flush()?;
                self.close_current();
            }
        }
        if self.current.is_none() {
            self.open_next()?;
        }
        if new_job {
            if let Some(c) = self.current.as_mut() {
                c.jobs += 1;
            }
        }
        self.last_key = Some(key);
        Ok(())
    }

    /// End the record begun last, of `rows` rows: encodes a batch once `batch_rows` rows are
    /// buffered.
    pub(crate) fn end_record(&mut self, rows: usize) -> Result<()> {
        self.buf_records += 1;
        self.buf_rows += rows;
        if self.buf_rows >= self.ctx.batch_rows {
            self.flush()?;
        }
        Ok(())
    }

    /// Finish the last file; returns every file written (empty if no record was pushed).
    pub(crate) fn finish(mut self) -> Result<Vec<StagedPart>> {
        self.flush()?;
        self.close_current();
        // Every writer is waited for; on an error the files already staged are discarded when
        // the sink drops.
        let mut result = Ok(());
        for mut c in std::mem::take(&mut self.closing) {
            match c.finish() {
                Ok((rows, bytes)) => {
                    let counts = (rows, bytes, c.jobs);
                    let part = StagedPart::new(self.ctx, self.dir, self.table, c.name, counts);
                    self.staged.push(part);
                }
                Err(e) => {
                    let _ = remove_file(&c.tmp);
                    if result.is_ok() {
                        result = Err(e);
                    }
                }
            }
        }
        result.map(|()| std::mem::take(&mut self.staged))
    }

    fn open_next(&mut self) -> Result<()> {
        let name = part_name(&self.ctx.writer, *self.next_part);
        *self.next_part += 1;
        let tmp = writer_staging_dir(self.dir, &self.ctx.writer).join(&name);
        let writer = PartWriter::create(
            tmp.clone(),
            self.ctx.schemas.get(self.table),
            &self.ctx.format,
            &self.ctx.meta,
            self.table,
        )?;
        let rg_rows = self.ctx.format.row_group_rows;
        self.current = Some(OpenPart::start(writer, name, tmp, self.table, rg_rows)?);
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf_records == 0 {
            return Ok(());
        }
        let batch = self.buf.take_batch(self.ctx)?;
        self.buf_records = 0;
        self.buf_rows = 0;
        if self.current.is_none() {
            self.open_next()?;
        }
        match self.current.as_mut() {
            Some(c) => c.write(batch),
            None => Ok(()),
        }
    }

    /// Queue the end of the current file (its writer finishes it; `finish` waits).
    fn close_current(&mut self) {
        if let Some(mut c) = self.current.take() {
            c.writer.close();
            self.closing.push(c);
        }
    }
}

impl<B: SinkBuffer> Drop for PartSink<'_, B> {
    /// A sink dropped before `finish` (an error on the way) leaves no files behind.
    fn drop(&mut self) {
        discard(&self.staged);
        for mut c in self
            .current
            .take()
            .into_iter()
            .chain(self.closing.drain(..))
        {
            // Wait for the writer thread, so the file is closed before it is removed.
            let _ = c.finish();
            let _ = remove_file(&c.tmp);
        }
    }
}

/// Encoding of one row group of a [`PlannedPart`], run on any thread.
type RowGroupTask<'a> = Box<dyn FnOnce() -> Result<Vec<ArrowColumnChunk>> + Send + 'a>;

/// One table's sorted records laid out as one part file: the file (created, still empty; it is
/// removed again if the part is dropped unwritten), and one encoding task per row group, cut
/// where the Arrow writer would cut them.
pub(crate) struct PlannedPart<'a> {
    table: Table,
    file: RowGroupPart,
    name: String,
    jobs: u64,
    /// Rows of each row group, in file order.
    group_rows: Vec<u64>,
    tasks: Vec<RowGroupTask<'a>>,
}

/// Lays out already-sorted `rows` as one part file (none if there are no rows): the same
/// batches as [`PartSink`] (records gathered until a batch has `batch_rows` rows),
/// cut into row groups of `row_group_rows` rows, so [`write_planned`] writes the same bytes as
/// pushing the records through a one-file [`PartSink`] (tested below).
pub(crate) fn plan_part<'a, T: TableRow + Sync>(
    ctx: &'a WriteCtx,
    dir: &Path,
    next_part: &mut u64,
    rows: &'a [T],
) -> Result<Option<PlannedPart<'a>>> {
    if rows.is_empty() {
        return Ok(None);
    }
    // Batches of records, each with its row count, and the number of distinct jobs.
    let mut batches: Vec<(Range<usize>, usize)> = Vec::new();
    let (mut start, mut batch_rows, mut jobs) = (0, 0, 0u64);
    let mut last_key = None;
    for (i, row) in rows.iter().enumerate() {
        let key = row.sort_key().0;
        if last_key != Some(key) {
            jobs += 1;
            last_key = Some(key);
        }
        batch_rows += row.row_count();
        if batch_rows >= ctx.batch_rows || i + 1 == rows.len() {
            batches.push((start..i + 1, batch_rows));
            start = i + 1;
            batch_rows = 0;
        }
    }
    // Row groups: pieces (batch, first row, rows) up to row_group_rows rows each.
    let group_max = ctx.format.row_group_rows.max(1);
    let mut groups: Vec<Vec<(Range<usize>, usize, usize)>> = vec![Vec::new()];
    let mut group_rows: Vec<u64> = vec![0];
    for (range, n) in batches {
        let mut offset = 0;
        while offset < n {
            let filled = *group_rows.last().unwrap_or(&0) as usize;
            if filled == group_max {
                groups.push(Vec::new());
                group_rows.push(0);
                continue;
            }
            let take = (n - offset).min(group_max - filled);
            if let (Some(g), Some(r)) = (groups.last_mut(), group_rows.last_mut()) {
                g.push((range.clone(), offset, take));
                *r += take as u64;
            }
            offset += take;
        }
    }
    let name = part_name(&ctx.writer, *next_part);
    *next_part += 1;
    let tmp = writer_staging_dir(dir, &ctx.writer).join(&name);
    let file = PartWriter::create(
        tmp.clone(),
        ctx.schemas.get(T::TABLE),
        &ctx.format,
        &ctx.meta,
        T::TABLE,
    )?
    .into_row_groups()?;
    let mut tasks: Vec<RowGroupTask<'a>> = Vec::with_capacity(groups.len());
    for (index, pieces) in groups.into_iter().enumerate() {
        let writers = file.column_writers(index)?;
        let path = tmp.clone();
        tasks.push(Box::new(move || {
            let schema = ctx.schemas.get(T::TABLE);
            let batches = pieces.into_iter().map(|(range, offset, take)| {
                let batch = T::encode(&ctx.schemas, &rows[range])?;
                Ok(if offset == 0 && take == batch.num_rows() {
                    batch
                } else {
                    batch.slice(offset, take)
                })
            });
            encode_row_group(schema, writers, batches, &path, T::TABLE)
        }));
    }
    Ok(Some(PlannedPart {
        table: T::TABLE,
        file,
        name,
        jobs,
        group_rows,
        tasks,
    }))
}

/// Writes planned part files: the row groups of all of them are encoded at once on up to
/// `threads` threads (the encoding is most of a commit's work) while the calling thread assembles
/// the files, each as soon as its row groups are encoded: appended in order, then footed and
/// fsynced on a thread of its own, so one file's fsync overlaps the assembly of the next and the
/// encoding still running.
/// The file with the most rows is encoded first: its bytes, the most to write back, are ready
/// first. The parts are returned in `planned` order; the bytes of every file are those of a
/// one-thread run. On an error every file is removed and the error returned.
pub(crate) fn write_planned(
    ctx: &WriteCtx,
    dir: &Path,
    planned: Vec<PlannedPart<'_>>,
    threads: usize,
) -> Result<Vec<StagedPart>> {
    let count = planned.len();
    // Most rows first (stable: equal sizes keep their planned order). Once the workers are done
    // a commit's end is the fsync of its biggest file (bench-e3: 12 MB of curves, 15-20 ms on
    // this VM's disk, against 3 ms for the 1 MB jobs part), so that file is encoded and written
    // back first while the smaller parts are still being encoded. (Jobs first, the longest
    // encoding first, left the curves' fsync waiting at the end.)
    let mut planned: Vec<(usize, PlannedPart<'_>)> = planned.into_iter().enumerate().collect();
    planned.sort_by_key(|(_, p)| std::cmp::Reverse(p.group_rows.iter().sum::<u64>()));
    let mut files = Vec::with_capacity(count);
    let mut tasks: Vec<RowGroupTask<'_>> = Vec::new();
    for (position, p) in planned {
        tasks.extend(p.tasks);
        files.push((position, p.table, p.file, p.name, p.jobs, p.group_rows));
    }
    let groups = tasks.len();
    let encoded = EncodedGroups::new(groups);
    let queue = Mutex::new(tasks.into_iter().enumerate().collect::<VecDeque<_>>());
    let mut staged: Vec<(usize, StagedPart)> = Vec::with_capacity(count);
    let result = std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, groups.max(1)) {
            s.spawn(|| loop {
                let next = queue.lock().unwrap_or_else(|p| p.into_inner()).pop_front();
                let Some((i, task)) = next else { break };
                // A panic in an encoder must not leave the assembler waiting for its group.
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(task))
                    .unwrap_or_else(|_| {
                        Err(StoreError::Internal {
                            what: format!("encoding row group {i} of a commit panicked"),
                        })
                    });
                encoded.put(i, r);
            });
        }
        // A file not finished when an error returns is removed by its drop; finished ones below.
        let mut finishing = Vec::with_capacity(count);
        let assembled = (|| -> Result<()> {
            let mut next_group = 0;
            for (position, table, mut file, name, jobs, group_rows) in files {
                for rows in group_rows {
                    file.append(encoded.take(next_group)?, rows)?;
                    next_group += 1;
                }
                finishing.push(s.spawn(move || {
                    let (rows, bytes) = file.finish()?;
                    Ok((
                        position,
                        StagedPart::new(ctx, dir, table, name, (rows, bytes, jobs)),
                    ))
                }));
            }
            Ok(())
        })();
        if assembled.is_err() {
            // Encoders stop after their current group.
            queue.lock().unwrap_or_else(|p| p.into_inner()).clear();
        }
        // Every started finish is waited for, so each finished file is either staged (and
        // discarded below on an error) or removed by its drop.
        let mut result = assembled;
        for handle in finishing {
            let finished: Result<(usize, StagedPart)> = handle.join().unwrap_or_else(|_| {
                Err(StoreError::Internal {
                    what: "finishing a part file of a commit panicked".to_string(),
                })
            });
            match finished {
                Ok(part) => staged.push(part),
                Err(e) => {
                    if result.is_ok() {
                        result = Err(e);
                    }
                }
            }
        }
        result
    });
    staged.sort_by_key(|(position, _)| *position);
    let staged: Vec<StagedPart> = staged.into_iter().map(|(_, s)| s).collect();
    if result.is_err() {
        discard(&staged);
    }
    result.map(|()| staged)
}

/// The encoded row groups of a commit, filled by the encoding threads in any order and taken by
/// the assembling thread in file order.
struct EncodedGroups {
    slots: Mutex<Vec<Option<Result<Vec<ArrowColumnChunk>>>>>,
    filled: Condvar,
}

impl EncodedGroups {
    fn new(groups: usize) -> Self {
        Self {
            slots: Mutex::new((0..groups).map(|_| None).collect()),
            filled: Condvar::new(),
        }
    }

    fn put(&self, group: usize, encoded: Result<Vec<ArrowColumnChunk>>) {
        let mut slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        slots[group] = Some(encoded);
        self.filled.notify_all();
    }

    /// Waits until `group` is encoded and takes it.
    fn take(&self, group: usize) -> Result<Vec<ArrowColumnChunk>> {
        let mut slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            match slots.get_mut(group) {
                None => {
                    return Err(StoreError::Internal {
                        what: format!("row group {group} of a commit was not planned"),
                    })
                }
                Some(slot) => {
                    if let Some(encoded) = slot.take() {
                        return encoded;
                    }
                }
            }
            slots = self.filled.wait(slots).unwrap_or_else(|p| p.into_inner());
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::record::{CurveRows, JobRow};
    use crate::schema::{NormSet, SignalLayout};

    pub(crate) fn ctx(row_group_rows: usize, batch_rows: usize) -> WriteCtx {
        let norms = NormSet::new(["l2", "linf"]).unwrap();
        WriteCtx {
            schemas: TableSchemas::new(
                norms,
                SignalLayout {
                    outputs: 1,
                    inputs: 1,
                },
            ),
            format: PartFormat {
                row_group_rows,
                zstd_level: 1,
            },
            meta: FileMeta {
                study_text: "[study]".into(),
                study_hash: "00".into(),
                tool_version: "test".into(),
            },
            batch_rows,
            writer: crate::layout::MAIN_WRITER.to_string(),
        }
    }

    /// Sorted curves of `jobs` jobs with 0..=12 trials each.
    pub(crate) fn curves(jobs: u64) -> Vec<CurveRows> {
        (0..jobs)
            .map(|j| {
                let trials = ((j * 7) % 13) as u32;
                CurveRows {
                    job_key: u128::from(j) * 0x1_0000_0001,
                    trials,
                    errors: (0..2)
                        .map(|k| {
                            (0..trials)
                                .map(|t| (j as f64 + 1.0) / f64::from(2 * t + k + 1))
                                .collect()
                        })
                        .collect(),
                }
            })
            .collect()
    }

    /// Sorted job rows of `jobs` jobs, every column varying, some null.
    pub(crate) fn job_rows(jobs: u64) -> Vec<JobRow> {
        (0..jobs)
            .map(|j| {
                let x = j as f64;
                JobRow {
                    job_key: u128::from(j) * 0x1_0000_0001,
                    study: "sink".into(),
                    plant: format!("plant{}", j % 3),
                    reference: format!("ref{}", j % 2),
                    law: ["fast", "p-type"][(j % 2) as usize].into(),
                    lp1: (j % 2 == 0).then_some(0.1 * x),
                    ld1: Some(0.2 * x),
                    dt: 1e-3 * (1.0 + x),
                    n_samples: 21 + j as u32,
                    seed: u64::MAX - j,
                    rho_bar: (j % 3 != 0).then_some(0.5 + x),
                    theorem_holds: (j % 4 != 0).then_some(j % 3 == 0),
                    trials_run: (j % 13) as u32,
                    converged: j % 2 == 1,
                    trials_to_tol: (j % 5 == 0).then_some(j as u32),
                    termination: ["tolerance", "max_trials"][(j % 2) as usize].into(),
                    final_err: vec![Some(x / 7.0), (j % 3 == 0).then_some(x)],
                    best_err: vec![Some(x / 9.0), None],
                    max_ratio: Some(x.sqrt()),
                    kernel: (j % 5 != 0).then(|| "state-space".to_string()),
                    error: (j % 7 == 0).then(|| format!("error {j}")),
                    ..JobRow::default()
                }
            })
            .collect()
    }

    /// The jobs table (45 columns, nulls, dictionaries, zstd) through the parallel commit path:
    /// exactly the bytes of the streaming sink, whatever the thread count and row-group cut.
    #[test]
    fn planned_jobs_parts_are_the_bytes_of_the_streaming_sink() {
        let rows = job_rows(50);
        for (row_group_rows, batch_rows) in [(1000, 16), (30, 7), (10, 8)] {
            let c = ctx(row_group_rows, batch_rows);
            let root = tempfile::tempdir().unwrap();
            let streamed = streamed_part(&c, &root.path().join("streamed"), &rows);
            assert_eq!(streamed.entry.rows, 50);
            for threads in [1, 2, 3] {
                let dir = root.path().join(format!("planned-{threads}"));
                assert_planned_is_streamed(&c, &dir, &rows, threads, &streamed);
            }
        }
    }

    pub(crate) fn staging(dir: &Path) {
        std::fs::create_dir_all(writer_staging_dir(dir, crate::layout::MAIN_WRITER)).unwrap();
    }

    /// `batches` of `table` written by the plain Arrow writer with all of its own statistics,
    /// and by [`SplitEncoder`] (half of the columns on a helper thread, the statistics of the
    /// columns `computed_statistics` names from the store): the two files' bytes.
    pub(crate) fn arrow_and_split_bytes(
        c: &WriteCtx,
        dir: &Path,
        table: Table,
        batches: &[RecordBatch],
    ) -> (Vec<u8>, Vec<u8>) {
        let schema = c.schemas.get(table);
        let props = crate::part::properties_with(
            &c.format,
            &c.meta,
            table,
            schema,
            crate::part::StatisticsBy::Parquet,
        )
        .unwrap();
        let plain = dir.join("plain.parquet");
        let file = std::fs::File::create(&plain).unwrap();
        let mut w =
            parquet::arrow::ArrowWriter::try_new(file, schema.clone(), Some(props)).unwrap();
        for b in batches {
            w.write(b).unwrap();
        }
        w.close().unwrap();
        let split = dir.join("split.parquet");
        let part = PartWriter::create(split.clone(), schema, &c.format, &c.meta, table).unwrap();
        let rows = c.format.row_group_rows;
        let mut enc =
            SplitEncoder::new(part.into_row_groups().unwrap(), schema.clone(), table, rows);
        for b in batches {
            enc.write(b).unwrap();
        }
        let (written, bytes) = enc.finish().unwrap();
        let total: usize = batches.iter().map(RecordBatch::num_rows).sum();
        assert_eq!(written as usize, total);
        let split = std::fs::read(&split).unwrap();
        assert_eq!(bytes as usize, split.len());
        (std::fs::read(&plain).unwrap(), split)
    }

    #[test]
    fn the_split_encoder_writes_the_bytes_of_the_arrow_writer() {
        // Row groups cut inside batches, at their ends, and larger than the whole file; batches of
        // one row to 64; the jobs table (nulls, dictionaries) and the curves table.
        for (row_group_rows, batch_rows) in [(1000, 16), (30, 7), (10, 10), (7, 64), (3, 1)] {
            let c = ctx(row_group_rows, batch_rows);
            let tmp = tempfile::tempdir().unwrap();
            let jobs: Vec<RecordBatch> = job_rows(57)
                .chunks(batch_rows)
                .map(|rows| JobRow::encode(&c.schemas, rows).unwrap())
                .collect();
            let curves: Vec<RecordBatch> = curves(23)
                .chunks(batch_rows.div_ceil(6))
                .map(|rows| CurveRows::encode(&c.schemas, rows).unwrap())
                .collect();
            for (table, batches) in [(Table::Jobs, jobs), (Table::Curves, curves)] {
                let (plain, split) = arrow_and_split_bytes(&c, tmp.path(), table, &batches);
                let groups = parquet::file::reader::SerializedFileReader::new(
                    std::fs::File::open(tmp.path().join("split.parquet")).unwrap(),
                )
                .map(|r| parquet::file::reader::FileReader::metadata(&r).num_row_groups())
                .unwrap();
                assert!(
                    plain == split,
                    "{table}, row groups of {row_group_rows}, batches of {batch_rows}: \
                     {} against {} bytes ({groups} row groups)",
                    split.len(),
                    plain.len()
                );
            }
        }
    }

    #[test]
    fn a_batch_of_another_table_is_an_error_of_the_split_encoder_and_leaves_no_file() {
        let c = ctx(10, 4);
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("part.parquet");
        let schema = c.schemas.get(Table::Jobs);
        let part = PartWriter::create(path.clone(), schema, &c.format, &c.meta, Table::Jobs);
        let part = part.unwrap().into_row_groups().unwrap();
        let mut enc = SplitEncoder::new(part, schema.clone(), Table::Jobs, 10);
        let jobs = JobRow::encode(&c.schemas, &job_rows(3)).unwrap();
        enc.write(&jobs).unwrap();
        // The curves table's batch has fewer columns than the jobs table has fields.
        let wrong = CurveRows::encode(&c.schemas, &curves(3)).unwrap();
        let err = enc.write(&wrong).unwrap_err();
        assert!(err.to_string().contains("columns"), "{err}");
        drop(enc);
        assert!(!path.exists());
    }

    /// `rows` pushed through a one-file streaming sink into `dir`: the one part it wrote.
    fn streamed_part<T: TableRow + Clone>(c: &WriteCtx, dir: &Path, rows: &[T]) -> StagedPart {
        staging(dir);
        let mut next = 1;
        let mut sink = PartSink::<Records<T>>::new(c, dir, &mut next, u64::MAX);
        for r in rows {
            sink.push(r.clone()).unwrap();
        }
        let mut staged = sink.finish().unwrap();
        assert_eq!(staged.len(), 1);
        staged.remove(0)
    }

    /// `rows` through the parallel commit path (planned, written on `threads` threads) into
    /// `dir` give one part with the counts and exactly the bytes of `streamed`.
    fn assert_planned_is_streamed<T: TableRow + Sync>(
        c: &WriteCtx,
        dir: &Path,
        rows: &[T],
        threads: usize,
        streamed: &StagedPart,
    ) {
        staging(dir);
        let mut next = 1;
        let planned = plan_part(c, dir, &mut next, rows).unwrap().unwrap();
        let staged = write_planned(c, dir, vec![planned], threads).unwrap();
        assert_eq!(next, 2);
        assert_eq!(staged.len(), 1);
        assert_eq!(staged[0].entry.rows, streamed.entry.rows);
        assert_eq!(staged[0].entry.jobs, streamed.entry.jobs);
        assert_eq!(staged[0].entry.bytes, streamed.entry.bytes);
        let (got, expected) = (std::fs::read(&staged[0].tmp), std::fs::read(&streamed.tmp));
        assert!(
            got.unwrap() == expected.unwrap(),
            "{} rows, row groups of {}, batches of {}, {threads} threads: the files differ",
            rows.len(),
            c.format.row_group_rows,
            c.batch_rows
        );
    }

    /// The parallel commit path writes exactly the bytes of the streaming sink, whatever the
    /// thread count, with row groups cut inside batches and inside jobs.
    #[test]
    fn planned_parts_are_the_bytes_of_the_streaming_sink() {
        let rows = curves(60);
        for (row_group_rows, batch_rows) in [(37, 10), (5, 64), (1000, 7), (50, 50)] {
            let c = ctx(row_group_rows, batch_rows);
            let root = tempfile::tempdir().unwrap();
            let streamed = streamed_part(&c, &root.path().join("streamed"), &rows);
            let meta = parquet::file::reader::SerializedFileReader::new(
                std::fs::File::open(&streamed.tmp).unwrap(),
            )
            .unwrap();
            let groups = parquet::file::reader::FileReader::metadata(&meta).num_row_groups();
            let total: u64 = rows.iter().map(|r| u64::from(r.trials)).sum();
            assert_eq!(groups as u64, total.div_ceil(row_group_rows as u64));
            for threads in [1, 2, 3] {
                let dir = root.path().join(format!("planned-{threads}"));
                assert_planned_is_streamed(&c, &dir, &rows, threads, &streamed);
            }
        }
    }

    /// Several parts in one commit: written largest first, returned in planned order, each with
    /// the bytes it has when written alone on one thread.
    #[test]
    fn parts_of_one_commit_come_back_in_planned_order_with_their_own_bytes() {
        let c = ctx(16, 8);
        let (small, large) = (curves(7), curves(90));
        let root = tempfile::tempdir().unwrap();
        let alone = |rows: &[CurveRows], name: &str| {
            let dir = root.path().join(name);
            staging(&dir);
            let mut next = 1;
            let planned = plan_part(&c, &dir, &mut next, rows).unwrap().unwrap();
            let staged = write_planned(&c, &dir, vec![planned], 1).unwrap();
            std::fs::read(&staged[0].tmp).unwrap()
        };
        let (small_bytes, large_bytes) = (alone(&small, "small"), alone(&large, "large"));
        for threads in [1, 2, 3] {
            let dir = root.path().join(format!("both-{threads}"));
            staging(&dir);
            let mut next = 1;
            let planned = vec![
                plan_part(&c, &dir, &mut next, &small).unwrap().unwrap(),
                plan_part(&c, &dir, &mut next, &large).unwrap().unwrap(),
            ];
            let staged = write_planned(&c, &dir, planned, threads).unwrap();
            assert_eq!(staged.len(), 2);
            assert_eq!(
                staged[0].entry.file,
                part_name(&c.writer, 1),
                "{threads} threads"
            );
            assert_eq!(
                staged[1].entry.file,
                part_name(&c.writer, 2),
                "{threads} threads"
            );
            assert!(std::fs::read(&staged[0].tmp).unwrap() == small_bytes);
            assert!(std::fs::read(&staged[1].tmp).unwrap() == large_bytes);
        }
    }

    /// A row group whose encoding fails or panics fails the whole write: the error comes back
    /// (no hang waiting for the group) and no file of the commit is left, finished or not. The
    /// large part is written first: a failure in the small part comes after the large one has
    /// been footed and fsynced (on its own thread), which must then be removed too.
    #[test]
    fn a_failing_or_panicking_row_group_leaves_no_file() {
        let c = ctx(16, 8);
        let (small, large) = (curves(7), curves(90));
        let root = tempfile::tempdir().unwrap();
        let cases = [
            (false, 1, 0),
            (false, 2, 0),
            (false, 2, 3),
            (false, 3, 5),
            (true, 1, 0),
            (true, 2, 0),
            (true, 3, 1),
        ];
        for (case, panics) in [("error", false), ("panic", true)] {
            for (in_small, threads, bad) in cases {
                let dir = root
                    .path()
                    .join(format!("{case}-{in_small}-{threads}-{bad}"));
                staging(&dir);
                let mut next = 1;
                let mut small_part = plan_part(&c, &dir, &mut next, &small).unwrap().unwrap();
                let mut large_part = plan_part(&c, &dir, &mut next, &large).unwrap().unwrap();
                assert!(small_part.tasks.len() > 1 && large_part.tasks.len() > 5);
                // Group `bad` of one of the parts fails.
                let target = if in_small {
                    &mut small_part
                } else {
                    &mut large_part
                };
                target.tasks[bad] = Box::new(move || {
                    if panics {
                        panic!("encoder panics");
                    }
                    Err(StoreError::Internal {
                        what: "injected".into(),
                    })
                });
                let err =
                    write_planned(&c, &dir, vec![small_part, large_part], threads).unwrap_err();
                let expected = if panics { "panicked" } else { "injected" };
                assert!(err.to_string().contains(expected), "{err}");
                let left: Vec<_> =
                    std::fs::read_dir(writer_staging_dir(&dir, crate::layout::MAIN_WRITER))
                        .unwrap()
                        .collect();
                assert!(
                    left.is_empty(),
                    "{case} in the {} part, {threads} threads: {left:?}",
                    if in_small { "small" } else { "large" }
                );
            }
        }
    }

    /// A part planned but never written (a later table failed to plan, say) leaves no file.
    /// A buffer whose batches the file refuses (a schema of one Int32 column).
    struct WrongBatches;

    impl SinkBuffer for WrongBatches {
        fn take_batch(&mut self, _: &WriteCtx) -> Result<RecordBatch> {
            let column: arrow_array::ArrayRef =
                std::sync::Arc::new(arrow_array::Int32Array::from(vec![1, 2]));
            Ok(RecordBatch::try_from_iter([("x", column)]).unwrap())
        }
    }

    /// A batch the part file's writer thread fails on comes back as the sink's error (naming
    /// the file), and no file of the sink is left, whether the failure shows while batches are
    /// still queued or only when the sink finishes.
    #[test]
    fn a_batch_the_writer_refuses_is_an_error_and_leaves_no_file() {
        let c = ctx(1000, 2);
        for records in [1, 2, 40] {
            let root = tempfile::tempdir().unwrap();
            let dir = root.path();
            staging(dir);
            let mut next = 1;
            let mut sink = PartSink::with_buffer(&c, dir, &mut next, Table::Jobs, 3, WrongBatches);
            let pushed = (0..records).try_for_each(|key| {
                sink.begin_record(key)?;
                sink.end_record(1)
            });
            let err = match pushed {
                Err(e) => {
                    drop(sink);
                    e
                }
                Ok(()) => sink.finish().unwrap_err(),
            };
            let text = err.to_string();
            assert!(text.contains("part-"), "{records} records: {text}");
            let left: Vec<_> =
                std::fs::read_dir(writer_staging_dir(dir, crate::layout::MAIN_WRITER))
                    .unwrap()
                    .collect();
            assert!(left.is_empty(), "{records} records: {left:?}");
        }
    }

    #[test]
    fn a_dropped_plan_removes_its_file() {
        let c = ctx(10, 10);
        let root = tempfile::tempdir().unwrap();
        staging(root.path());
        let mut next = 1;
        let rows = curves(5);
        let planned = plan_part(&c, root.path(), &mut next, &rows).unwrap();
        let staging_dir = writer_staging_dir(root.path(), crate::layout::MAIN_WRITER);
        let files = || std::fs::read_dir(&staging_dir).unwrap().count();
        assert!(planned.is_some());
        assert_eq!(files(), 1);
        drop(planned);
        assert_eq!(files(), 0);
    }

    #[test]
    fn no_rows_plan_no_file() {
        let c = ctx(10, 10);
        let root = tempfile::tempdir().unwrap();
        staging(root.path());
        let mut next = 4;
        assert!(plan_part::<CurveRows>(&c, root.path(), &mut next, &[])
            .unwrap()
            .is_none());
        assert_eq!(next, 4);
        let staged = write_planned(&c, root.path(), Vec::new(), 2).unwrap();
        assert!(staged.is_empty());
    }
}
