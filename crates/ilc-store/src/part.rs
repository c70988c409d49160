//! Parquet part files: writing one (zstd but for the curves' error norms, dictionary-encoded strings, bounded
//! row groups, study metadata in the footer) under its temporary name, and reading one back (schema checked, batches streamed).

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::{DataType, SchemaRef};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReader,
    ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::arrow_writer::{
    compute_leaves, ArrowColumnChunk, ArrowColumnWriter, ArrowRowGroupWriterFactory,
};
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::{KeyValue, SortingColumn};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::ColumnPath;

use arrow_array::cast::AsArray;

use crate::batch_thread::BatchThread;
use crate::column_stats::{computed_statistics, ColumnStats};
use crate::error::{io_err, pq_err, Result, StoreError};
use crate::key::{parse_job_key_hex, JobKey};
use crate::layout::start_writeback;
use crate::schema::{Table, SCHEMA_VERSION};

/// Footer key-value metadata key: canonical study text.
pub const META_STUDY_TEXT: &str = "ilc_sweep.study_text";
/// Footer key-value metadata key: study hash.
pub const META_STUDY_HASH: &str = "ilc_sweep.study_hash";
/// Footer key-value metadata key: version of the tool that wrote the file.
pub const META_TOOL_VERSION: &str = "ilc_sweep.tool_version";
/// Footer key-value metadata key: results schema version.
pub const META_SCHEMA_VERSION: &str = "ilc_sweep.schema_version";
/// Footer key-value metadata key: table name (`jobs`, `curves`, `signals`).
pub const META_TABLE: &str = "ilc_sweep.table";

/// How part files are encoded.
#[derive(Debug, Clone)]
pub struct PartFormat {
    /// Maximum rows per row group (the issue asks for 10^5–10^6; tests use small values).
    pub row_group_rows: usize,
    /// zstd level (1–22).
    pub zstd_level: i32,
}

impl Default for PartFormat {
    fn default() -> Self {
        Self {
            row_group_rows: 262_144,
            zstd_level: 1,
        }
    }
}

/// What goes into every part file's footer besides the data.
#[derive(Debug, Clone)]
pub(crate) struct FileMeta {
    pub study_text: String,
    pub study_hash: String,
    pub tool_version: String,
}

/// Who computes the statistics of the columns [`computed_statistics`] names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum StatisticsBy {
    /// The store ([`ColumnStats::fill`]): what it writes.
    Store,
    /// The Parquet writer, value by value: the reference the store's are tested against.
    #[cfg(test)]
    Parquet,
}

/// The Parquet writer properties of a part file of `table` (compression, dictionaries, row-group
/// size, sorting columns, footer metadata).
pub(crate) fn properties(
    format: &PartFormat,
    meta: &FileMeta,
    table: Table,
    schema: &SchemaRef,
) -> Result<WriterProperties> {
    properties_with(format, meta, table, schema, StatisticsBy::Store)
}

/// [`properties`], with the statistics of the columns [`computed_statistics`] names computed by
/// `by`.
pub(crate) fn properties_with(
    format: &PartFormat,
    meta: &FileMeta,
    table: Table,
    schema: &SchemaRef,
    by: StatisticsBy,
) -> Result<WriterProperties> {
    let level = ZstdLevel::try_new(format.zstd_level)
        .map_err(pq_err(format!("zstd level {}", format.zstd_level)))?;
    let kv = vec![
        KeyValue::new(META_STUDY_TEXT.to_string(), meta.study_text.clone()),
        KeyValue::new(META_STUDY_HASH.to_string(), meta.study_hash.clone()),
        KeyValue::new(META_TOOL_VERSION.to_string(), meta.tool_version.clone()),
        KeyValue::new(META_SCHEMA_VERSION.to_string(), SCHEMA_VERSION.to_string()),
        KeyValue::new(META_TABLE.to_string(), table.name().to_string()),
    ];
    // Rows are written sorted by job_key (then trial); say so, so query engines can use it.
    let sorting = match table {
        Table::Jobs => vec![SortingColumn {
            column_idx: 0,
            descending: false,
            nulls_first: false,
        }],
        Table::Curves | Table::Signals => vec![
            SortingColumn {
                column_idx: 0,
                descending: false,
                nulls_first: false,
            },
            SortingColumn {
                column_idx: 1,
                descending: false,
                nulls_first: false,
            },
        ],
    };
    let mut builder = WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_dictionary_enabled(true)
        .set_max_row_group_row_count(Some(format.row_group_rows.max(1)))
        .set_created_by(format!("ilc-sweep {}", meta.tool_version))
        .set_key_value_metadata(Some(kv))
        .set_sorting_columns(Some(sorting));
    // A job's key is unique in the jobs table: a dictionary of it would be as large as the
    // column, built for nothing (the curves and signals tables repeat it on every row).
    if table == Table::Jobs {
        builder = builder.set_column_dictionary_enabled(ColumnPath::from("job_key"), false);
    }
    // The curves' and signals' job_key and float columns get their statistics from the store
    // (`ColumnStats::fill`), computed per run of a key and by plain comparisons.
    if by == StatisticsBy::Store {
        for field in schema.fields() {
            if computed_statistics(table, field).is_some() {
                let column = ColumnPath::from(field.name().as_str());
                builder = builder.set_column_statistics_enabled(column, EnabledStatistics::None);
            }
        }
    }
    // Measured values (norms, bounds, signals) almost never repeat: a dictionary for them is
    // built, then abandoned for plain encoding, on every page. Plain from the start.
    // The curves table's error norms are the bulk of a run's bytes and are incompressible
    // mantissas: zstd saved 12% of bench-e3's curves (12.2 -> 10.8 MB) for about 15% of the
    // whole run's CPU time, so they are stored uncompressed. Everything else stays zstd (the jobs
    // table's floats halve under it).
    for field in schema.fields() {
        if matches!(field.data_type(), DataType::Float64 | DataType::Float32) {
            let column = ColumnPath::from(field.name().as_str());
            builder = builder.set_column_dictionary_enabled(column.clone(), false);
            if table == Table::Curves {
                builder = builder.set_column_compression(column, Compression::UNCOMPRESSED);
            }
        }
    }
    Ok(builder.build())
}

/// A part file created under its temporary name, with the Arrow writer's properties, schema
/// and footer; its row groups are encoded separately ([`PartWriter::into_row_groups`]).
pub(crate) struct PartWriter {
    path: PathBuf,
    writer: ArrowWriter<File>,
    schema: SchemaRef,
}

impl PartWriter {
    /// Create (truncate) the temporary file `path`.
    pub(crate) fn create(
        path: PathBuf,
        schema: &SchemaRef,
        format: &PartFormat,
        meta: &FileMeta,
        table: Table,
    ) -> Result<Self> {
        let file = File::create(&path).map_err(io_err("create", &path))?;
        let writer = ArrowWriter::try_new(
            file,
            schema.clone(),
            Some(properties(format, meta, table, schema)?),
        )
        .map_err(pq_err(&path))?;
        Ok(Self {
            path,
            writer,
            schema: schema.clone(),
        })
    }

    /// The schema of the file's batches.
    pub(crate) fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    /// The file, written row group by row group from column chunks encoded elsewhere
    /// ([`encode_row_group`], [`SplitEncoder`], on other threads): nothing is written to it yet.
    pub(crate) fn into_row_groups(self) -> Result<RowGroupPart> {
        let (writer, factory) = self
            .writer
            .into_serialized_writer()
            .map_err(pq_err(&self.path))?;
        Ok(RowGroupPart {
            path: self.path,
            writer,
            factory,
            rows: 0,
            finished: false,
        })
    }
}

/// fsyncs a finished part file and returns its size in bytes.
fn durable_size(file: &File, path: &Path) -> Result<u64> {
    file.sync_all().map_err(io_err("fsync", path))?;
    Ok(file.metadata().map_err(io_err("stat", path))?.len())
}

/// A part file written from row groups encoded separately: the same properties, schema and
/// footer as the Arrow writer's, so the file is byte for byte the one `ArrowWriter` writes from
/// the same batches cut at the same row-group boundaries.
pub(crate) struct RowGroupPart {
    path: PathBuf,
    writer: SerializedFileWriter<File>,
    factory: ArrowRowGroupWriterFactory,
    rows: u64,
    /// Footed and fsynced: the file stays when the part is dropped.
    finished: bool,
}

impl RowGroupPart {
    /// Fresh column writers for row group `index` (to be filled by [`encode_row_group`]).
    pub(crate) fn column_writers(&self, index: usize) -> Result<Vec<ArrowColumnWriter>> {
        self.factory
            .create_column_writers(index)
            .map_err(pq_err(&self.path))
    }

    /// Append the next row group (`rows` rows) from its encoded column chunks.
    pub(crate) fn append(&mut self, chunks: Vec<ArrowColumnChunk>, rows: u64) -> Result<()> {
        let mut group = self.writer.next_row_group().map_err(pq_err(&self.path))?;
        for chunk in chunks {
            chunk
                .append_to_row_group(&mut group)
                .map_err(pq_err(&self.path))?;
        }
        group.close().map_err(pq_err(&self.path))?;
        self.rows += rows;
        // Its bytes go to disk while the next groups are encoded, not all in the final fsync.
        start_writeback(self.writer.inner());
        Ok(())
    }

    /// Write the footer and fsync; returns (rows, bytes). The file is complete and durable
    /// afterwards.
    pub(crate) fn finish(mut self) -> Result<(u64, u64)> {
        self.writer.finish().map_err(pq_err(&self.path))?;
        let bytes = durable_size(self.writer.inner(), &self.path)?;
        self.finished = true;
        Ok((self.rows, bytes))
    }
}

impl Drop for RowGroupPart {
    /// A part dropped before [`RowGroupPart::finish`] succeeded (an error on the way) leaves
    /// no file behind.
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Encodes the batches of one row group into `writers` (from [`RowGroupPart::column_writers`])
/// exactly as the Arrow writer does (leaves of each column in schema order), and closes them.
pub(crate) fn encode_row_group(
    schema: &SchemaRef,
    writers: Vec<ArrowColumnWriter>,
    batches: impl Iterator<Item = Result<RecordBatch>>,
    path: &Path,
    table: Table,
) -> Result<Vec<ArrowColumnChunk>> {
    let mut fields = FieldWriters::new(0..schema.fields().len(), writers, schema, table, path)?;
    for batch in batches {
        fields.write(schema, &batch?, path, table)?;
    }
    fields.close(path)
}

/// The column writers of one row group for the schema's fields `fields` (their leaves, in
/// schema order): all of them, or one share of a row group encoded on several threads.
struct FieldWriters {
    fields: std::ops::Range<usize>,
    writers: Vec<ArrowColumnWriter>,
    /// The columns whose statistics the store computes ([`computed_statistics`]), by their
    /// position among these fields, with what they were given.
    stats: Vec<(usize, ColumnStats)>,
}

impl FieldWriters {
    /// The writers of `fields` of a `table` row group (one leaf per field when the store
    /// computes any of their statistics).
    fn new(
        fields: std::ops::Range<usize>,
        writers: Vec<ArrowColumnWriter>,
        schema: &SchemaRef,
        table: Table,
        path: &Path,
    ) -> Result<Self> {
        let stats: Vec<(usize, ColumnStats)> = (schema.fields().iter().enumerate())
            .filter(|(i, _)| fields.contains(i))
            .filter_map(|(i, f)| {
                Some((
                    i - fields.start,
                    ColumnStats::new(computed_statistics(table, f)?),
                ))
            })
            .collect();
        if !stats.is_empty() && writers.len() != fields.len() {
            return Err(StoreError::Internal {
                what: format!(
                    "{}: {} column writers for the {table} table's {} fields",
                    path.display(),
                    writers.len(),
                    fields.len()
                ),
            });
        }
        Ok(Self {
            fields,
            writers,
            stats,
        })
    }

    /// Encode `batch`'s columns of these fields.
    fn write(
        &mut self,
        schema: &SchemaRef,
        batch: &RecordBatch,
        path: &Path,
        table: Table,
    ) -> Result<()> {
        let mut leaf_writers = self.writers.iter_mut();
        let (fields, columns) = (schema.fields(), batch.columns());
        let (Some(fields), Some(columns)) = (
            fields.get(self.fields.clone()),
            columns.get(self.fields.clone()),
        ) else {
            return Err(StoreError::Internal {
                what: format!(
                    "{}: a batch of {} columns for the {table} table's {} fields",
                    path.display(),
                    columns.len(),
                    fields.len()
                ),
            });
        };
        for (at, stats) in &mut self.stats {
            if let Some(column) = columns.get(*at) {
                stats.push(column, path)?;
            }
        }
        for (field, column) in fields.iter().zip(columns) {
            for leaf in compute_leaves(field, column).map_err(pq_err(path))? {
                let Some(w) = leaf_writers.next() else {
                    return Err(StoreError::Internal {
                        what: format!(
                            "{}: more leaf columns than column writers in the {table} table",
                            path.display()
                        ),
                    });
                };
                w.write(&leaf).map_err(pq_err(path))?;
            }
        }
        Ok(())
    }

    /// The encoded column chunks, in schema order.
    fn close(self, path: &Path) -> Result<Vec<ArrowColumnChunk>> {
        let chunks = self
            .writers
            .into_iter()
            .map(|w| w.close().map_err(pq_err(path)));
        let mut chunks: Vec<ArrowColumnChunk> = chunks.collect::<Result<_>>()?;
        for (at, stats) in &self.stats {
            if let Some(chunk) = chunks.get_mut(*at) {
                stats.fill(chunk, path)?;
            }
        }
        Ok(chunks)
    }
}

/// Writes a stream of batches into a [`RowGroupPart`], cutting row groups every `row_group_rows`
/// rows as the Arrow writer does, and encoding the second half of every row group's columns on
/// a helper thread while the calling thread encodes the first: a merged file (45 columns for
/// the jobs table) is encoded on two cores. The bytes are those of the Arrow writer: each
/// column chunk is encoded alone and they are appended in schema order.
pub(crate) struct SplitEncoder {
    part: RowGroupPart,
    schema: SchemaRef,
    table: Table,
    row_group_rows: usize,
    /// The row group being filled and its rows.
    group: Option<SplitGroup>,
    rows: usize,
    index: usize,
}

/// One row group in [`SplitEncoder`]: the first fields' writers here, the rest on `helper`.
struct SplitGroup {
    own: FieldWriters,
    helper: Option<Helper>,
}

/// A thread encoding one row group's later fields from the batches it is sent.
type Helper = BatchThread<Vec<ArrowColumnChunk>>;

impl SplitEncoder {
    /// Write `part` (nothing written yet) with row groups of `row_group_rows` rows.
    pub(crate) fn new(
        part: RowGroupPart,
        schema: SchemaRef,
        table: Table,
        row_group_rows: usize,
    ) -> Self {
        Self {
            part,
            schema,
            table,
            row_group_rows: row_group_rows.max(1),
            group: None,
            rows: 0,
            index: 0,
        }
    }

    /// Append a batch, cut where the row groups end.
    pub(crate) fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        let mut rest = batch.clone();
        while rest.num_rows() > 0 {
            let take = rest.num_rows().min(self.row_group_rows - self.rows);
            let piece = rest.slice(0, take);
            rest = rest.slice(take, rest.num_rows() - take);
            let group = match self.group.as_mut() {
                Some(g) => g,
                None => {
                    let g = self.start_group()?;
                    self.group.insert(g)
                }
            };
            group.write(&self.schema, &piece, &self.part.path, self.table)?;
            self.rows += take;
            if self.rows == self.row_group_rows {
                self.close_group()?;
            }
        }
        Ok(())
    }

    /// Append the last row group, write the footer and fsync; returns (rows, bytes).
    pub(crate) fn finish(mut self) -> Result<(u64, u64)> {
        if self.rows > 0 {
            self.close_group()?;
        }
        self.part.finish()
    }

    fn start_group(&self) -> Result<SplitGroup> {
        let writers = self.part.column_writers(self.index)?;
        SplitGroup::new(writers, &self.schema, &self.part.path, self.table)
    }

    fn close_group(&mut self) -> Result<()> {
        let rows = std::mem::take(&mut self.rows) as u64;
        self.index += 1;
        let Some(group) = self.group.take() else {
            return Ok(());
        };
        let chunks = group.close(&self.part.path)?;
        self.part.append(chunks, rows)
    }
}

impl SplitGroup {
    /// The row group of `writers` (all of the schema's leaves): the first half of the fields
    /// encoded by the caller, the second half on a helper thread.
    fn new(
        mut writers: Vec<ArrowColumnWriter>,
        schema: &SchemaRef,
        path: &Path,
        table: Table,
    ) -> Result<Self> {
        let n = schema.fields().len();
        // A flat schema has one leaf per field: its fields split at a leaf. Otherwise (never
        // for the results tables) the whole row group is encoded here.
        let split = writers.len() == n && n >= 2;
        let half = if split { n / 2 } else { n };
        let later = split
            .then(|| FieldWriters::new(half..n, writers.split_off(half), schema, table, path))
            .transpose()?;
        let own = FieldWriters::new(0..half, writers, schema, table, path)?;
        let helper = later
            .map(|fields| start_helper(fields, schema.clone(), path, table))
            .transpose()?;
        Ok(SplitGroup { own, helper })
    }

    fn write(
        &mut self,
        schema: &SchemaRef,
        batch: &RecordBatch,
        path: &Path,
        table: Table,
    ) -> Result<()> {
        if let Some(h) = self.helper.as_mut() {
            h.send(batch.clone())?;
        }
        self.own.write(schema, batch, path, table)
    }

    /// Every chunk of the row group, in schema order.
    fn close(mut self, path: &Path) -> Result<Vec<ArrowColumnChunk>> {
        let own = self.own.close(path);
        let later = match self.helper.take() {
            Some(mut h) => h.finish()?,
            None => Vec::new(),
        };
        let mut chunks = own?;
        chunks.extend(later);
        Ok(chunks)
    }
}

/// Start the thread encoding `fields` of the row group from the batches it is sent.
fn start_helper(
    fields: FieldWriters,
    schema: SchemaRef,
    path: &Path,
    table: Table,
) -> Result<Helper> {
    let file = path.to_path_buf();
    let what = format!("encoding columns of {}", path.display());
    BatchThread::spawn("ilc-store-cols", what, move |queue| {
        let mut fields = fields;
        for batch in queue {
            fields.write(&schema, &batch, &file, table)?;
        }
        fields.close(&file)
    })
    .map_err(io_err("start a column encoder thread for", path))
}

/// Open a part file for reading, checking its columns against `expected` (names and types, in order).
pub(crate) fn open_part(
    path: &Path,
    expected: &SchemaRef,
    table: Table,
    batch_rows: usize,
) -> Result<ParquetRecordBatchReader> {
    open_part_as(path, expected, None, table, batch_rows)
}

/// [`open_part`], but batches come in `read_as` (the same columns, some of them read as other
/// Arrow types: e.g. a string column as a dictionary, straight from the file's dictionary pages).
pub(crate) fn open_part_as(
    path: &Path,
    expected: &SchemaRef,
    read_as: Option<&SchemaRef>,
    table: Table,
    batch_rows: usize,
) -> Result<ParquetRecordBatchReader> {
    let bad = |reason: String| StoreError::BadPart {
        path: path.to_path_buf(),
        table: table.name(),
        reason,
    };
    let file = File::open(path).map_err(io_err("open", path))?;
    let metadata =
        ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).map_err(pq_err(path))?;
    check_schema(metadata.schema(), expected).map_err(bad)?;
    let metadata = match read_as {
        Some(schema) => ArrowReaderMetadata::try_new(
            metadata.metadata().clone(),
            ArrowReaderOptions::new().with_schema(schema.clone()),
        )
        .map_err(pq_err(path))?,
        None => metadata,
    };
    let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, metadata);
    builder
        .with_batch_size(batch_rows.max(1))
        .build()
        .map_err(pq_err(path))
}

fn check_schema(found: &SchemaRef, expected: &SchemaRef) -> std::result::Result<(), String> {
    let names = |s: &SchemaRef| {
        s.fields()
            .iter()
            .map(|f| format!("{}: {}", f.name(), f.data_type()))
            .collect::<Vec<_>>()
    };
    let (f, e) = (names(found), names(expected));
    if f != e {
        return Err(format!(
            "columns are [{}], expected [{}]",
            f.join(", "),
            e.join(", ")
        ));
    }
    Ok(())
}

/// Read only the `job_key` column of a `jobs` part.
pub(crate) fn read_job_keys(path: &Path, expected: &SchemaRef) -> Result<Vec<JobKey>> {
    let bad = |reason: String| StoreError::BadPart {
        path: path.to_path_buf(),
        table: "jobs",
        reason,
    };
    let file = File::open(path).map_err(io_err("open", path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    check_schema(builder.schema(), expected).map_err(bad)?;
    let mask = ProjectionMask::leaves(builder.parquet_schema(), [0]);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(65_536)
        .build()
        .map_err(pq_err(path))?;
    let mut keys = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|source| StoreError::Arrow {
            context: format!("reading {}", path.display()),
            source,
        })?;
        for text in batch.column(0).as_string::<i32>().iter() {
            let text = text.ok_or_else(|| bad("null job_key".to_string()))?;
            keys.push(parse_job_key_hex(text).map_err(|e| bad(e.to_string()))?);
        }
    }
    Ok(keys)
}

/// Rows of a part file as its footer states them (nothing but the footer is read).
pub(crate) fn read_row_count(path: &Path) -> Result<u64> {
    let file = File::open(path).map_err(io_err("open", path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    Ok(u64::try_from(builder.metadata().file_metadata().num_rows()).unwrap_or(u64::MAX))
}

/// Footer key-value metadata of a part file.
pub fn read_part_metadata(path: &Path) -> Result<Vec<(String, Option<String>)>> {
    let file = File::open(path).map_err(io_err("open", path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    let kv = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .cloned()
        .unwrap_or_default();
    Ok(kv.into_iter().map(|kv| (kv.key, kv.value)).collect())
}
