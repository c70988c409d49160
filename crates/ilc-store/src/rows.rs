//! The one trait tying each record type to its table: sort key, row count, encoder and decoder. The writer
//! and the reader are written once, generically over it (merges move columns instead: `merge.rs`).

use std::collections::VecDeque;
use std::path::PathBuf;

use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReader;

use crate::decode::{decode_jobs, CurveAssembler, DecodeResult, SignalAssembler};
use crate::encode::{encode_curves, encode_jobs, encode_signals};
use crate::error::{Result, StoreError};
use crate::key::JobKey;
use crate::part::open_part;
use crate::record::{CurveRows, JobRow, SignalRows};
use crate::schema::{Table, TableSchemas};

/// Incremental batch decoder of one table.
pub trait RowDecoder: Send {
    /// The record type produced.
    type Row;
    /// Decode a batch, appending completed records.
    fn push(&mut self, batch: &RecordBatch, out: &mut VecDeque<Self::Row>) -> DecodeResult<()>;
    /// Emit a record still being assembled at the end of the file.
    fn finish(&mut self, out: &mut VecDeque<Self::Row>);
}

/// A record type stored in one table ([`JobRow`] → `jobs`, [`CurveRows`] → `curves`, [`SignalRows`] →
/// `signals`).
pub trait TableRow: Sized + Send {
    /// The table holding these records.
    const TABLE: Table;
    /// Its decoder.
    type Decoder: RowDecoder<Row = Self>;
    /// Order of rows inside every part file: (job key, trial).
    fn sort_key(&self) -> (JobKey, u32);
    /// Table rows this record occupies.
    fn row_count(&self) -> usize;
    /// Encode records (in the given order) as one batch.
    fn encode(schemas: &TableSchemas, rows: &[Self]) -> Result<RecordBatch>;
    /// A fresh decoder for this study's layout.
    fn decoder(schemas: &TableSchemas) -> Self::Decoder;
}

/// Decoder of `jobs` batches.
pub struct JobDecoder(usize);

impl RowDecoder for JobDecoder {
    type Row = JobRow;
    fn push(&mut self, batch: &RecordBatch, out: &mut VecDeque<JobRow>) -> DecodeResult<()> {
        decode_jobs(batch, self.0, out)
    }
    fn finish(&mut self, _out: &mut VecDeque<JobRow>) {}
}

impl RowDecoder for CurveAssembler {
    type Row = CurveRows;
    fn push(&mut self, batch: &RecordBatch, out: &mut VecDeque<CurveRows>) -> DecodeResult<()> {
        CurveAssembler::push(self, batch, out)
    }
    fn finish(&mut self, out: &mut VecDeque<CurveRows>) {
        CurveAssembler::finish(self, out)
    }
}

impl RowDecoder for SignalAssembler {
    type Row = SignalRows;
    fn push(&mut self, batch: &RecordBatch, out: &mut VecDeque<SignalRows>) -> DecodeResult<()> {
        SignalAssembler::push(self, batch, out)
    }
    fn finish(&mut self, out: &mut VecDeque<SignalRows>) {
        SignalAssembler::finish(self, out)
    }
}

impl TableRow for JobRow {
    const TABLE: Table = Table::Jobs;
    type Decoder = JobDecoder;
    fn sort_key(&self) -> (JobKey, u32) {
        (self.job_key, 0)
    }
    fn row_count(&self) -> usize {
        1
    }
    fn encode(schemas: &TableSchemas, rows: &[Self]) -> Result<RecordBatch> {
        encode_jobs(&schemas.jobs, schemas.norms.len(), rows)
    }
    fn decoder(schemas: &TableSchemas) -> JobDecoder {
        JobDecoder(schemas.norms.len())
    }
}

impl TableRow for CurveRows {
    const TABLE: Table = Table::Curves;
    type Decoder = CurveAssembler;
    fn sort_key(&self) -> (JobKey, u32) {
        (self.job_key, 0)
    }
    fn row_count(&self) -> usize {
        self.trials as usize
    }
    fn encode(schemas: &TableSchemas, rows: &[Self]) -> Result<RecordBatch> {
        encode_curves(schemas.batch(Table::Curves), schemas.norms.len(), rows)
    }
    fn decoder(schemas: &TableSchemas) -> CurveAssembler {
        CurveAssembler::new(schemas.norms.len())
    }
}

impl TableRow for SignalRows {
    const TABLE: Table = Table::Signals;
    type Decoder = SignalAssembler;
    fn sort_key(&self) -> (JobKey, u32) {
        (self.job_key, self.trial)
    }
    fn row_count(&self) -> usize {
        self.t.len()
    }
    fn encode(schemas: &TableSchemas, rows: &[Self]) -> Result<RecordBatch> {
        encode_signals(schemas.batch(Table::Signals), schemas.layout, rows)
    }
    fn decoder(schemas: &TableSchemas) -> SignalAssembler {
        SignalAssembler::new(schemas.layout)
    }
}

/// Records of one part file, streamed batch by batch.
pub struct PartRows<T: TableRow> {
    path: PathBuf,
    reader: ParquetRecordBatchReader,
    decoder: T::Decoder,
    queue: VecDeque<T>,
    done: bool,
}

impl<T: TableRow> PartRows<T> {
    /// Open part file `path` of `T`'s table.
    pub(crate) fn open(path: PathBuf, schemas: &TableSchemas, batch_rows: usize) -> Result<Self> {
        let reader = open_part(&path, schemas.get(T::TABLE), T::TABLE, batch_rows)?;
        Ok(Self {
            path,
            reader,
            decoder: T::decoder(schemas),
            queue: VecDeque::new(),
            done: false,
        })
    }
}

impl<T: TableRow> Iterator for PartRows<T> {
    type Item = Result<T>;

    fn next(&mut self) -> Option<Result<T>> {
        loop {
            if let Some(row) = self.queue.pop_front() {
                return Some(Ok(row));
            }
            if self.done {
                return None;
            }
            match self.reader.next() {
                Some(Ok(batch)) => {
                    if let Err(reason) = self.decoder.push(&batch, &mut self.queue) {
                        self.done = true;
                        return Some(Err(StoreError::BadPart {
                            path: self.path.clone(),
                            table: T::TABLE.name(),
                            reason,
                        }));
                    }
                }
                Some(Err(source)) => {
                    self.done = true;
                    return Some(Err(StoreError::Arrow {
                        context: format!("reading {}", self.path.display()),
                        source,
                    }));
                }
                None => {
                    self.done = true;
                    self.decoder.finish(&mut self.queue);
                }
            }
        }
    }
}
