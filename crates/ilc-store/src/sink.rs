//! Writing sorted records into part files: a [`PartSink`] encodes records in batches, writes them under
//! temporary names and, when asked, starts a new file at a job boundary once a file is big enough. The
//! resulting [`StagedPart`]s are complete and fsynced but not yet committed; the caller commits them by
//! writing the manifest and then publishes them (renames to their final names).

use std::path::{Path, PathBuf};

use crate::error::Result;
use crate::key::JobKey;
use crate::layout::{fsync_dir, part_name, remove_file, rename, table_dir, writer_staging_dir};
use crate::manifest::PartEntry;
use crate::part::{FileMeta, PartFormat, PartWriter};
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

struct OpenPart {
    writer: PartWriter,
    name: String,
    jobs: u64,
}

/// Writes records of one table, already in (job key, trial) order, into one or more part files.
pub(crate) struct PartSink<'a, T: TableRow> {
    ctx: &'a WriteCtx,
    dir: &'a Path,
    next_part: &'a mut u64,
    split_rows: u64,
    buf: Vec<T>,
    buf_rows: usize,
    last_key: Option<JobKey>,
    current: Option<OpenPart>,
    staged: Vec<StagedPart>,
}

impl<'a, T: TableRow> PartSink<'a, T> {
    /// A sink numbering its files from `*next_part`, starting a new file at the first job boundary after
    /// `split_rows` rows (`u64::MAX`: one file).
    pub(crate) fn new(
        ctx: &'a WriteCtx,
        dir: &'a Path,
        next_part: &'a mut u64,
        split_rows: u64,
    ) -> Self {
        Self {
            ctx,
            dir,
            next_part,
            split_rows: split_rows.max(1),
            buf: Vec::new(),
            buf_rows: 0,
            last_key: None,
            current: None,
            staged: Vec::new(),
        }
    }

    /// Append a record.
    pub(crate) fn push(&mut self, row: T) -> Result<()> {
        let key = row.sort_key().0;
        let new_job = self.last_key != Some(key);
        if new_job {
            let written =
                self.current.as_ref().map_or(0, |c| c.writer.rows()) + self.buf_rows as u64;
            if written >= self.split_rows {
                self.flush()?;
                self.close_current()?;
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
        self.buf_rows += row.row_count();
        self.buf.push(row);
        if self.buf_rows >= self.ctx.batch_rows {
            self.flush()?;
        }
        Ok(())
    }

    /// Write sorted records straight from a slice into one file (no copies), then finish.
    pub(crate) fn write_slice(mut self, rows: &[T]) -> Result<Vec<StagedPart>> {
        if rows.is_empty() {
            return self.finish();
        }
        self.open_next()?;
        let mut start = 0;
        let mut chunk_rows = 0;
        for (i, row) in rows.iter().enumerate() {
            let key = row.sort_key().0;
            if self.last_key != Some(key) {
                if let Some(c) = self.current.as_mut() {
                    c.jobs += 1;
                }
                self.last_key = Some(key);
            }
            chunk_rows += row.row_count();
            if chunk_rows >= self.ctx.batch_rows || i + 1 == rows.len() {
                let batch = T::encode(&self.ctx.schemas, &rows[start..=i])?;
                if let Some(c) = self.current.as_mut() {
                    c.writer.write(&batch)?;
                }
                start = i + 1;
                chunk_rows = 0;
            }
        }
        self.finish()
    }

    /// Finish the last file; returns every file written (empty if no record was pushed).
    pub(crate) fn finish(mut self) -> Result<Vec<StagedPart>> {
        self.flush()?;
        self.close_current()?;
        Ok(std::mem::take(&mut self.staged))
    }

    fn open_next(&mut self) -> Result<()> {
        let name = part_name(&self.ctx.writer, *self.next_part);
        *self.next_part += 1;
        let tmp = writer_staging_dir(self.dir, &self.ctx.writer).join(&name);
        let writer = PartWriter::create(
            tmp,
            self.ctx.schemas.get(T::TABLE),
            &self.ctx.format,
            &self.ctx.meta,
            T::TABLE,
        )?;
        self.current = Some(OpenPart {
            writer,
            name,
            jobs: 0,
        });
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let batch = T::encode(&self.ctx.schemas, &self.buf)?;
        self.buf.clear();
        self.buf_rows = 0;
        if self.current.is_none() {
            self.open_next()?;
        }
        match self.current.as_mut() {
            Some(c) => c.writer.write(&batch),
            None => Ok(()),
        }
    }

    fn close_current(&mut self) -> Result<()> {
        if let Some(c) = self.current.take() {
            let (rows, bytes) = c.writer.finish()?;
            self.staged.push(StagedPart {
                table: T::TABLE,
                tmp: writer_staging_dir(self.dir, &self.ctx.writer).join(&c.name),
                path: table_dir(self.dir, T::TABLE).join(&c.name),
                entry: PartEntry {
                    file: c.name,
                    rows,
                    bytes,
                    jobs: c.jobs,
                    tool_version: self.ctx.meta.tool_version.clone(),
                },
            });
        }
        Ok(())
    }
}

impl<T: TableRow> Drop for PartSink<'_, T> {
    /// A sink dropped before `finish` (an error on the way) leaves no files behind.
    fn drop(&mut self) {
        discard(&self.staged);
        if let Some(c) = self.current.take() {
            let tmp = writer_staging_dir(self.dir, &self.ctx.writer).join(&c.name);
            drop(c);
            let _ = remove_file(&tmp);
        }
    }
}
