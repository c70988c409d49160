//! Merging committed part files into fewer, larger ones. Every part is sorted by (job key, trial), so a
//! k-way merge keeps that order; the merged files replace their sources in one manifest commit, after which
//! the sources are deleted and the merged files renamed into place (a crash in between is finished by the
//! next open).
//!
//! The merge moves columns, not records: it reads each source's Arrow batches, picks their rows in key
//! order and gathers each output batch column by column (`interleave`), so no row is decoded into a
//! record and encoded again. The batches, and so the files, are those a [`PartSink`] fed the decoded
//! records in key order writes, byte for byte (tested below).

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ArrayBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, DictionaryArray, Int32Array, Int64Array, RecordBatch, StringArray,
};
use arrow_select::interleave::interleave;
use parquet::arrow::arrow_reader::ParquetRecordBatchReader;

use crate::error::{Result, StoreError};
use crate::key::{parse_job_key_hex, JobKey};
use crate::layout::{remove_file, table_dir};
use crate::manifest::{write_manifest, Manifest, PartEntry};
use crate::part::open_part_as;
use crate::schema::Table;
use crate::sink::{discard, publish, sync_staging, PartSink, SinkBuffer, StagedPart, WriteCtx};

/// What one record of a table is, for the merge: the rows a [`PartSink`] record holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Record {
    /// A `jobs` row.
    Row,
    /// A job's rows (`curves`: one per trial).
    Job,
    /// A job's rows of one trial (`signals`: one per sample).
    Trial,
}

impl Record {
    fn of(table: Table) -> Self {
        match table {
            Table::Jobs => Record::Row,
            Table::Curves => Record::Job,
            Table::Signals => Record::Trial,
        }
    }
}

/// A batch's `job_key` column: strings (`jobs`) or a dictionary of them (`curves`, `signals`, read
/// as stored).
enum KeyColumn<'a> {
    Strings(&'a StringArray),
    Dictionary(&'a DictionaryArray<Int32Type>),
}

impl<'a> KeyColumn<'a> {
    fn of(batch: &'a RecordBatch) -> Self {
        match batch.column(0).as_dictionary_opt::<Int32Type>() {
            Some(d) => KeyColumn::Dictionary(d),
            None => KeyColumn::Strings(batch.column(0).as_string::<i32>()),
        }
    }

    fn text(&self, i: usize) -> &'a str {
        match self {
            KeyColumn::Strings(s) => s.value(i),
            KeyColumn::Dictionary(d) => {
                let values: &'a StringArray = d.values().as_string::<i32>();
                values.value(d.keys().value(i) as usize)
            }
        }
    }
}

/// One part being merged: its batches as they are read, and the record that comes next.
struct Source {
    path: PathBuf,
    table: Table,
    reader: ParquetRecordBatchReader,
    /// The batch being read (`None` once the file is exhausted), with a number unique in this merge.
    batch: Option<(RecordBatch, u64)>,
    pos: usize,
    /// The next record's (key, trial) and key text; trial is 0 for `jobs` and `curves` records.
    head: (JobKey, i64),
    head_text: String,
}

impl Source {
    fn open(path: PathBuf, ctx: &WriteCtx, table: Table, numbers: &mut u64) -> Result<Self> {
        // Curves and signals repeat each job's key on every row: read it as the dictionary the
        // file stores (`schema::batch_schema`), not as a string per row.
        let read_as = (table != Table::Jobs).then(|| ctx.schemas.batch(table));
        let reader = open_part_as(
            &path,
            ctx.schemas.get(table),
            read_as,
            table,
            ctx.batch_rows,
        )?;
        let mut s = Self {
            path,
            table,
            reader,
            batch: None,
            pos: 0,
            head: (0, 0),
            head_text: String::new(),
        };
        s.next_batch(numbers)?;
        s.read_head(None)?;
        Ok(s)
    }

    fn bad(&self, reason: String) -> StoreError {
        StoreError::BadPart {
            path: self.path.clone(),
            table: self.table.name(),
            reason,
        }
    }

    /// Read the next non-empty batch (or note the end of the file).
    fn next_batch(&mut self, numbers: &mut u64) -> Result<()> {
        self.pos = 0;
        self.batch = None;
        for batch in self.reader.by_ref() {
            let batch = batch.map_err(|source| StoreError::Arrow {
                context: format!("reading {}", self.path.display()),
                source,
            })?;
            if batch.num_rows() > 0 {
                *numbers += 1;
                self.batch = Some((batch, *numbers));
                break;
            }
        }
        Ok(())
    }

    /// The column holding the trial as far as records go (none where a record holds all trials).
    fn trials<'b>(&self, batch: &'b RecordBatch) -> Option<&'b Int64Array> {
        (Record::of(self.table) == Record::Trial)
            .then(|| batch.column(1).as_primitive::<Int64Type>())
    }

    /// Whether row `i` of a batch (its `keys` and `trials`) belongs to the head record (row
    /// `i - 1`, if in this batch, does).
    fn continues(&self, keys: &KeyColumn, trials: Option<&Int64Array>, i: usize) -> bool {
        if Record::of(self.table) == Record::Row {
            return false;
        }
        // Equal dictionary indices are equal keys; only a change of index needs the text.
        let same_index = matches!(keys, KeyColumn::Dictionary(d)
            if i > 0 && d.keys().value(i) == d.keys().value(i - 1));
        let same_key = same_index || keys.text(i) == self.head_text;
        same_key && trials.map_or(0, |t| t.value(i)) == self.head.1
    }

    /// Take the record at the current row as the head, checking it comes after `previous`.
    fn read_head(&mut self, previous: Option<(JobKey, i64)>) -> Result<()> {
        let Some((batch, _)) = &self.batch else {
            return Ok(());
        };
        let text = KeyColumn::of(batch).text(self.pos);
        let trial = self.trials(batch).map_or(0, |t| t.value(self.pos));
        let key = parse_job_key_hex(text).map_err(|e| self.bad(e.to_string()))?;
        if previous.is_some_and(|p| p >= (key, trial)) {
            return Err(self.bad(format!(
                "rows are not in (job_key, trial) order at job {text}, trial {trial}"
            )));
        }
        self.head = (key, trial);
        self.head_text.clear();
        self.head_text.push_str(text);
        Ok(())
    }

    /// Move the head record's rows into `picks` (it may continue into the next batches); returns
    /// its row count.
    fn take_record(&mut self, picks: &mut Picks, numbers: &mut u64) -> Result<usize> {
        let mut rows = 0;
        while let Some((batch, number)) = &self.batch {
            let n = batch.num_rows();
            let (keys, trials) = (KeyColumn::of(batch), self.trials(batch));
            let start = self.pos;
            let mut end = start + 1;
            while end < n && self.continues(&keys, trials, end) {
                end += 1;
            }
            picks.add(batch, *number, start..end, (self.head.0, &self.head_text));
            rows += end - start;
            self.pos = end;
            if end < n {
                break;
            }
            self.next_batch(numbers)?;
            let more = match &self.batch {
                Some((next, _)) => self.continues(&KeyColumn::of(next), self.trials(next), 0),
                None => false,
            };
            if !more {
                break;
            }
        }
        let previous = self.head;
        self.read_head(Some(previous))?;
        Ok(rows)
    }
}

/// The rows picked for the next output batch: which rows of which source batches, in output order.
struct Picks {
    table: Table,
    /// Source batches picked from since the last output batch, with their numbers.
    batches: Vec<(RecordBatch, u64)>,
    /// (index into `batches`, row) per output row.
    rows: Vec<(usize, usize)>,
    /// For the dictionary `job_key` of curves and signals (not kept for `jobs`): each output row's
    /// job, and the jobs' key texts with the last job's key.
    job_of_row: Vec<i32>,
    job_texts: StringBuilder,
    last_job: Option<JobKey>,
}

impl Picks {
    fn new(table: Table) -> Self {
        Self {
            table,
            batches: Vec::new(),
            rows: Vec::new(),
            job_of_row: Vec::new(),
            job_texts: StringBuilder::new(),
            last_job: None,
        }
    }

    /// Pick rows `range` of `batch` (numbered `number`), all of the job `key` (and its text).
    fn add(&mut self, batch: &RecordBatch, number: u64, range: Range<usize>, key: (JobKey, &str)) {
        let b = match self.batches.iter().rposition(|(_, n)| *n == number) {
            Some(b) => b,
            None => {
                self.batches.push((batch.clone(), number));
                self.batches.len() - 1
            }
        };
        if self.table != Table::Jobs {
            if self.last_job != Some(key.0) {
                self.last_job = Some(key.0);
                self.job_texts.append_value(key.1);
            }
            let job = (self.job_texts.len() - 1) as i32;
            self.job_of_row.extend(range.clone().map(|_| job));
        }
        self.rows.extend(range.map(|row| (b, row)));
    }
}

impl SinkBuffer for Picks {
    fn take_batch(&mut self, ctx: &WriteCtx) -> Result<RecordBatch> {
        let arrow = |source| StoreError::Arrow {
            context: format!("merging {} rows", self.table.name()),
            source,
        };
        let schema = ctx.schemas.batch(self.table);
        let mut columns: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
        for c in 0..schema.fields().len() {
            if c == 0 && self.table != Table::Jobs {
                // The encoders' dictionary job_key (see `schema::batch_schema`): one value per job.
                let values = self.job_texts.finish();
                let keys = Int32Array::from(std::mem::take(&mut self.job_of_row));
                let dict =
                    DictionaryArray::<Int32Type>::try_new(keys, Arc::new(values)).map_err(arrow)?;
                columns.push(Arc::new(dict));
                continue;
            }
            let arrays: Vec<&dyn Array> = self
                .batches
                .iter()
                .map(|(b, _)| b.column(c).as_ref())
                .collect();
            columns.push(interleave(&arrays, &self.rows).map_err(arrow)?);
        }
        let batch = RecordBatch::try_new(schema.clone(), columns).map_err(arrow)?;
        self.batches.clear();
        self.rows.clear();
        self.last_job = None;
        Ok(batch)
    }
}

/// Merge, for each `(table, victims)` of `work` (committed parts of that table, by file name), the
/// victims into files of about `split_rows` rows, commit all the replacements in one manifest and
/// publish them. The tables are merged at once, each on its own threads. `manifest` is updated in
/// place only once the commit is durable. Returns how many files the merges wrote.
pub(crate) fn merge_tables(
    dir: &Path,
    ctx: &WriteCtx,
    manifest: &mut Manifest,
    work: &[(Table, Vec<PartEntry>)],
    split_rows: u64,
) -> Result<usize> {
    let split_rows = split_rows.max(1);
    let work: Vec<&(Table, Vec<PartEntry>)> = work
        .iter()
        .filter(|(_, v)| v.len() >= 2 || v.iter().any(|p| p.rows > split_rows))
        .collect();
    if work.is_empty() {
        return Ok(0);
    }
    // Each table numbers its files from its own range: a merge of r rows writes at most
    // r / split_rows + 1 files (every file but the last holds split_rows rows or more).
    let mut next_part = manifest.next_part;
    let mut firsts = Vec::with_capacity(work.len());
    for (_, victims) in &work {
        let rows: u64 = victims.iter().map(|v| v.rows).sum();
        firsts.push(next_part);
        next_part += rows / split_rows + 1;
    }
    let merged: Vec<Result<Vec<StagedPart>>> = std::thread::scope(|s| {
        let handles: Vec<_> = work
            .iter()
            .zip(&firsts)
            .map(|((table, victims), &first)| {
                s.spawn(move || {
                    let tdir = table_dir(dir, *table);
                    let mut next = first;
                    let staged =
                        merge_files(ctx, dir, &mut next, *table, &tdir, victims, split_rows)?;
                    check_rows(*table, &tdir, victims, &staged).map(|()| staged)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(StoreError::Internal {
                        what: "merging part files panicked".to_string(),
                    })
                })
            })
            .collect()
    });
    let mut staged = Vec::with_capacity(work.len());
    let mut first_error = None;
    for m in merged {
        match m {
            Ok(parts) => staged.push(parts),
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    if let Some(e) = first_error {
        staged.iter().for_each(|s| discard(s));
        return Err(e);
    }
    let mut next = manifest.clone();
    next.generation += 1;
    next.next_part = next_part;
    for ((table, victims), parts) in work.iter().zip(&staged) {
        let listed = next.parts_mut(*table);
        listed.retain(|p| !victims.iter().any(|v| v.file == p.file));
        listed.extend(parts.iter().map(|s| s.entry.clone()));
    }
    if let Err(e) =
        sync_staging(dir, &ctx.writer).and_then(|()| write_manifest(dir, &ctx.writer, &next))
    {
        staged.iter().for_each(|s| discard(s));
        return Err(e);
    }
    *manifest = next;
    for ((table, victims), parts) in work.iter().zip(&staged) {
        finish_replacement(dir, *table, victims, parts)?;
    }
    Ok(staged.iter().map(Vec::len).sum())
}

/// A merge must write exactly the rows the manifest lists for its sources.
fn check_rows(
    table: Table,
    tdir: &Path,
    victims: &[PartEntry],
    staged: &[StagedPart],
) -> Result<()> {
    let rows_in: u64 = victims.iter().map(|v| v.rows).sum();
    let rows_out: u64 = staged.iter().map(|s| s.entry.rows).sum();
    if rows_in == rows_out {
        return Ok(());
    }
    discard(staged);
    Err(StoreError::BadPart {
        path: tdir.to_path_buf(),
        table: table.name(),
        reason: format!(
            "merging {} parts read {rows_out} rows, the manifest lists {rows_in}",
            victims.len()
        ),
    })
}

/// The k-way merge of `victims` (in `tdir`) into staged files of about `split_rows` rows.
fn merge_files(
    ctx: &WriteCtx,
    dir: &Path,
    next_part: &mut u64,
    table: Table,
    tdir: &Path,
    victims: &[PartEntry],
    split_rows: u64,
) -> Result<Vec<StagedPart>> {
    let mut numbers = 0;
    let mut sources = Vec::with_capacity(victims.len());
    for v in victims {
        sources.push(Source::open(tdir.join(&v.file), ctx, table, &mut numbers)?);
    }
    let mut sink = PartSink::with_buffer(ctx, dir, next_part, table, split_rows, Picks::new(table));
    let mut heap: BinaryHeap<Reverse<((JobKey, i64), usize)>> = sources
        .iter()
        .enumerate()
        .filter(|(_, s)| s.batch.is_some())
        .map(|(i, s)| Reverse((s.head, i)))
        .collect();
    while let Some(Reverse((_, i))) = heap.pop() {
        let src = &mut sources[i];
        sink.begin_record(src.head.0)?;
        let rows = src.take_record(&mut sink.buf, &mut numbers)?;
        sink.end_record(rows)?;
        if src.batch.is_some() {
            heap.push(Reverse((src.head, i)));
        }
    }
    sink.finish()
}

/// After the commit: delete the merged-away sources, then rename the merged files into place.
fn finish_replacement(
    dir: &Path,
    table: Table,
    victims: &[PartEntry],
    staged: &[StagedPart],
) -> Result<()> {
    let tdir = table_dir(dir, table);
    for v in victims {
        remove_file(&tdir.join(&v.file))?;
    }
    publish(staged)
}

/// Size tier of a part: floor(log_fan_in(rows)); parts of one tier are merged together once there are
/// `fan_in` of them, so each row is rewritten about log_fan_in(target / commit size) times.
fn tier(rows: u64, fan_in: usize) -> u32 {
    let fan = fan_in.max(2) as u64;
    let mut t = 0;
    let mut r = rows.max(1);
    while r >= fan {
        r /= fan;
        t += 1;
    }
    t
}

/// Which parts of `table` to merge now, if any: the parts below `target_rows` of the first tier holding at
/// least `fan_in` of them.
pub(crate) fn tiered_victims(
    manifest: &Manifest,
    table: Table,
    fan_in: usize,
    target_rows: u64,
) -> Vec<PartEntry> {
    let small: Vec<&PartEntry> = manifest
        .parts(table)
        .iter()
        .filter(|p| p.rows < target_rows)
        .collect();
    let mut tiers: Vec<u32> = small.iter().map(|p| tier(p.rows, fan_in)).collect();
    tiers.sort_unstable();
    tiers.dedup();
    for t in tiers {
        let group: Vec<PartEntry> = small
            .iter()
            .filter(|p| tier(p.rows, fan_in) == t)
            .map(|p| (*p).clone())
            .collect();
        if group.len() >= fan_in.max(2) {
            return group;
        }
    }
    Vec::new()
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::{merge_files, tier};
    use crate::layout::{rename, table_dir, writer_staging_dir, MAIN_WRITER};
    use crate::manifest::PartEntry;
    use crate::record::{JobRow, SignalRows};
    use crate::rows::TableRow;
    use crate::sink::tests::{ctx, curves, job_rows, staging};
    use crate::sink::{PartSink, Records, StagedPart, WriteCtx};
    use crate::StoreError;

    #[test]
    fn tiers_are_logarithmic() {
        assert_eq!(tier(0, 16), 0);
        assert_eq!(tier(15, 16), 0);
        assert_eq!(tier(16, 16), 1);
        assert_eq!(tier(255, 16), 1);
        assert_eq!(tier(256, 16), 2);
        assert_eq!(tier(5000, 16), 3);
    }

    /// Sorted signal rows: job j has j % 3 trials of j % 4 + 1 samples.
    fn signal_rows(jobs: u64) -> Vec<SignalRows> {
        let mut rows = Vec::new();
        for j in 0..jobs {
            for trial in 1..=(j % 3) as u32 {
                let n = (j % 4 + 1) as usize;
                let v = |k: f64| {
                    (0..n)
                        .map(|i| k * (j as f64 + i as f64) / f64::from(trial))
                        .collect()
                };
                rows.push(SignalRows {
                    job_key: u128::from(j) * 0x1_0000_0001,
                    trial,
                    t: v(0.01),
                    yd: v(1.0),
                    y: v(0.9),
                    u: v(2.0),
                    e: v(0.1),
                });
            }
        }
        rows
    }

    /// `rows` through the streaming sink into `dir`'s staging folder, split at `split_rows`; files
    /// numbered from `*next`.
    fn stream<T: TableRow + Clone>(
        c: &WriteCtx,
        dir: &Path,
        next: &mut u64,
        rows: &[T],
        split_rows: u64,
    ) -> Vec<StagedPart> {
        let mut sink = PartSink::<Records<T>>::new(c, dir, next, split_rows);
        for r in rows {
            sink.push(r.clone()).unwrap();
        }
        sink.finish().unwrap()
    }

    /// Committed-looking parts of `T`'s table in `dir`: record i goes to part `(i * 5 / 3) % parts`
    /// (each part stays sorted; neighbours land in different parts).
    fn scattered_parts<T: TableRow + Clone>(
        c: &WriteCtx,
        dir: &Path,
        rows: &[T],
        parts: usize,
    ) -> Vec<PartEntry> {
        staging(dir);
        std::fs::create_dir_all(table_dir(dir, T::TABLE)).unwrap();
        let mut next = 100;
        let mut entries = Vec::new();
        for p in 0..parts {
            let mine: Vec<T> = (0..rows.len())
                .filter(|i| (i * 5 / 3) % parts == p)
                .map(|i| rows[i].clone())
                .collect();
            for s in stream(c, dir, &mut next, &mine, u64::MAX) {
                rename(&s.tmp, &s.path).unwrap();
                entries.push(s.entry);
            }
        }
        entries
    }

    /// Merging scattered parts gives, file for file and byte for byte, what the streaming sink
    /// writes from the records in key order: the same batches, row groups and file splits.
    fn assert_merge_is_sorted_stream<T: TableRow + Clone>(rows: &[T]) {
        for (row_group_rows, batch_rows, split_rows, parts) in [
            (1000, 64, u64::MAX, 3),
            (30, 7, 40, 4),
            (10, 3, 25, 2),
            (64, 16, 1, 5),
        ] {
            let c = ctx(row_group_rows, batch_rows);
            let root = tempfile::tempdir().unwrap();
            let (merged_dir, oracle_dir) = (root.path().join("merged"), root.path().join("oracle"));
            let victims = scattered_parts(&c, &merged_dir, rows, parts);
            let tdir = table_dir(&merged_dir, T::TABLE);
            let mut next = 1;
            let merged = merge_files(
                &c,
                &merged_dir,
                &mut next,
                T::TABLE,
                &tdir,
                &victims,
                split_rows,
            )
            .unwrap();
            staging(&oracle_dir);
            let mut next_oracle = 1;
            let oracle = stream(&c, &oracle_dir, &mut next_oracle, rows, split_rows);
            assert_eq!(next, next_oracle);
            assert_eq!(merged.len(), oracle.len(), "{} files", T::TABLE.name());
            assert!(split_rows < u64::MAX || merged.len() == 1);
            for (m, o) in merged.iter().zip(&oracle) {
                assert_eq!(
                    (m.entry.rows, m.entry.jobs, m.entry.bytes),
                    (o.entry.rows, o.entry.jobs, o.entry.bytes)
                );
                assert_eq!(
                    std::fs::read(&m.tmp).unwrap(),
                    std::fs::read(&o.tmp).unwrap(),
                    "{} part {} ({row_group_rows}, {batch_rows}, {split_rows}, {parts})",
                    T::TABLE.name(),
                    m.entry.file
                );
            }
        }
    }

    #[test]
    fn merged_jobs_parts_are_the_bytes_of_the_sorted_rows_streamed() {
        assert_merge_is_sorted_stream(&job_rows(90));
    }

    #[test]
    fn merged_curves_parts_are_the_bytes_of_the_sorted_rows_streamed() {
        // Jobs of 1 to 12 trials: records cross the sources' batches of 3 and 7 rows. (A job of no
        // trials has no curve rows, so a part file, and a merge, holds none of it.)
        let rows: Vec<_> = curves(70).into_iter().filter(|c| c.trials > 0).collect();
        assert_merge_is_sorted_stream(&rows);
    }

    #[test]
    fn merged_signals_parts_are_the_bytes_of_the_sorted_rows_streamed() {
        assert_merge_is_sorted_stream(&signal_rows(60));
    }

    /// A part whose rows are out of key order is refused (naming the file), not merged into a
    /// file that breaks the sort order readers rely on.
    #[test]
    fn a_part_out_of_key_order_is_a_bad_part() {
        let c = ctx(1000, 8);
        let root = tempfile::tempdir().unwrap();
        let dir = root.path();
        let mut rows: Vec<JobRow> = job_rows(20);
        rows.swap(11, 12);
        staging(dir);
        std::fs::create_dir_all(table_dir(dir, crate::Table::Jobs)).unwrap();
        let mut next = 100;
        let mut victims = Vec::new();
        for part in [&rows[..], &job_rows(0)[..]] {
            for s in stream(&c, dir, &mut next, part, u64::MAX) {
                rename(&s.tmp, &s.path).unwrap();
                victims.push(s.entry);
            }
        }
        let tdir = table_dir(dir, crate::Table::Jobs);
        let err = merge_files(
            &c,
            dir,
            &mut next,
            crate::Table::Jobs,
            &tdir,
            &victims,
            u64::MAX,
        )
        .unwrap_err();
        match err {
            StoreError::BadPart { path, reason, .. } => {
                assert_eq!(path, tdir.join(&victims[0].file));
                assert!(reason.contains("not in (job_key, trial) order"), "{reason}");
            }
            other => panic!("expected BadPart, got {other:?}"),
        }
        // Nothing of the failed merge is left in the staging folder.
        let left: Vec<_> = std::fs::read_dir(writer_staging_dir(dir, MAIN_WRITER))
            .unwrap()
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
