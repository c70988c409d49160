//! Statistics of the `curves` and `signals` tables' columns computed by the store instead of
//! the Parquet writer: `job_key` from the runs of its dictionary keys, and the float columns
//! in a pass of plain comparisons.
//!
//! Those tables repeat a job's key on every row (a dictionary column with one value per run of
//! a key, see [`crate::schema::batch_schema`]). The Parquet writer's own statistics compare
//! every row's string with the running minimum and maximum: two `memcmp`s per row, about 46 M
//! of bench-e3's 1.67 G instructions for its 500,000 curve rows, and more for signals (a row per
//! sample). The same statistics need one comparison per run. Its float statistics take about
//! 22 instructions per value (comparisons in IEEE 754 total order); plain comparisons that
//! skip NaN take about 5, and total order only matters for the sign of a zero extreme and for
//! a page of nothing but NaN, which get a second pass.
//!
//! So these columns are written with the writer's statistics off ([`computed_statistics`] says
//! which, for [`crate::part::properties`] and the encoders alike), and [`ColumnStats::fill`]
//! then gives each chunk what the writer would have given it: the chunk's minimum, maximum,
//! null count, NaN count and unencoded size, and the column index (each page's minimum, maximum
//! and NaN count, the boundary order). The offset index, with each page's unencoded size, the
//! writer makes either way. The files are byte for byte the ones the writer makes with its own
//! statistics (tested, with NaN, infinities and signed zeros).

use std::cmp::Ordering;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int32Type};
use arrow_array::{Array, ArrayRef};
use arrow_schema::{DataType, Field};
use parquet::arrow::arrow_writer::ArrowColumnChunk;
use parquet::basic::{BoundaryOrder, Type as PhysicalType};
use parquet::data_type::ByteArray;
use parquet::file::metadata::ColumnIndexBuilder;
use parquet::file::statistics::{Statistics, ValueStatistics};

use crate::error::{pq_err, Result, StoreError};
use crate::schema::Table;

/// The writer's default truncation of min/max values, in statistics and in the column index
/// (the shorter of the two). Job keys (32 hex digits) are shorter, so nothing is truncated; a
/// longer value is refused rather than given statistics that would differ from the writer's.
const TRUNCATE_LENGTH: usize = {
    use parquet::file::properties::{
        DEFAULT_COLUMN_INDEX_TRUNCATE_LENGTH as INDEX, DEFAULT_STATISTICS_TRUNCATE_LENGTH as STATS,
    };
    match (INDEX, STATS) {
        (Some(a), Some(b)) if a < b => a,
        (_, Some(b)) => b,
        (Some(a), None) => a,
        (None, None) => usize::MAX,
    }
};

/// Which statistics of a column the store computes itself, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Computed {
    /// `job_key` of curves and signals: from its dictionary runs.
    Key,
    /// A non-nullable Float64 column of curves and signals.
    F64,
}

/// The statistics the store computes for `field` of `table` (the writer's are then off).
pub(crate) fn computed_statistics(table: Table, field: &Field) -> Option<Computed> {
    if table == Table::Jobs || field.is_nullable() {
        return None;
    }
    match field.data_type() {
        _ if field.name() == "job_key" => Some(Computed::Key),
        DataType::Float64 => Some(Computed::F64),
        _ => None,
    }
}

/// Rows per summarised block: the Parquet writer's mini-batch (its default write batch size,
/// which the store does not change). The writer ends a page only after a mini-batch, and each
/// batch it is given starts a new one, so every page is made of whole blocks of a batch.
const BLOCK_ROWS: usize = parquet::file::properties::DEFAULT_WRITE_BATCH_SIZE;

/// One column's statistics in one row group, as summaries of blocks of [`BLOCK_ROWS`] rows of
/// each batch: a few words per block, so no column is kept until the chunk is closed.
pub(crate) struct ColumnStats {
    kind: Computed,
    blocks: Vec<Block>,
}

/// The summary of a block of rows.
struct Block {
    rows: usize,
    span: Span,
}

/// The statistics of a range of rows.
#[derive(Clone)]
enum Span {
    /// `job_key`: the least and greatest key and the bytes of all the rows' keys.
    Key {
        min: Vec<u8>,
        max: Vec<u8>,
        bytes: i64,
    },
    /// Floats, exactly as the writer orders them (IEEE 754 total order): the extremes of the
    /// values that are not NaN and of the NaNs, and the NaN count.
    F64 {
        numbers: Option<(f64, f64)>,
        nan_range: Option<(f64, f64)>,
        nans: u64,
    },
}

impl ColumnStats {
    /// Statistics of kind `kind`, nothing written yet.
    pub(crate) fn new(kind: Computed) -> Self {
        Self {
            kind,
            blocks: Vec::new(),
        }
    }

    /// Summarise a batch's column, block by block from its first row.
    pub(crate) fn push(&mut self, column: &ArrayRef, path: &Path) -> Result<()> {
        match self.kind {
            Computed::Key => self.push_keys(column, path),
            Computed::F64 => self.push_floats(column, path),
        }
    }

    fn push_keys(&mut self, column: &ArrayRef, path: &Path) -> Result<()> {
        let Some(dict) = column.as_dictionary_opt::<Int32Type>() else {
            return Err(internal(path, "is not an Int32 dictionary"));
        };
        let Some(values) = dict.values().as_string_opt::<i32>() else {
            return Err(internal(path, "has no string dictionary"));
        };
        if dict.keys().null_count() > 0 || values.null_count() > 0 {
            return Err(internal(path, "holds a null"));
        }
        for keys in dict.keys().values().chunks(BLOCK_ROWS) {
            let mut span: Option<(&[u8], &[u8])> = None;
            let mut bytes = 0i64;
            let mut rest = keys;
            // One comparison per run of equal keys.
            while let Some(&k) = rest.first() {
                let run = rest.iter().position(|&x| x != k).unwrap_or(rest.len());
                rest = &rest[run..];
                let Some(i) = usize::try_from(k).ok().filter(|&i| i < values.len()) else {
                    return Err(internal(path, "has a key outside its dictionary"));
                };
                let value = values.value(i).as_bytes();
                if value.len() > TRUNCATE_LENGTH {
                    return Err(internal(path, "holds a value longer than 64 bytes"));
                }
                bytes += (value.len() * run) as i64;
                span = Some(match span {
                    None => (value, value),
                    Some((lo, hi)) => (lo.min(value), hi.max(value)),
                });
            }
            if let Some((min, max)) = span {
                let span = Span::Key {
                    min: min.to_vec(),
                    max: max.to_vec(),
                    bytes,
                };
                self.blocks.push(Block {
                    rows: keys.len(),
                    span,
                });
            }
        }
        Ok(())
    }

    fn push_floats(&mut self, column: &ArrayRef, path: &Path) -> Result<()> {
        let Some(values) = column.as_primitive_opt::<Float64Type>() else {
            return Err(internal(path, "is not a Float64 column"));
        };
        if values.null_count() > 0 {
            return Err(internal(path, "holds a null"));
        }
        for block in values.values().chunks(BLOCK_ROWS) {
            self.blocks.push(Block {
                rows: block.len(),
                span: float_span(block),
            });
        }
        Ok(())
    }

    /// Give the chunk (written with the writer's statistics off) the statistics and column
    /// index the writer computes for a required column of this kind. Should a page not be
    /// made of whole blocks (a writer that cut pages elsewhere), the chunk keeps no statistics:
    /// the file stays right, only less prunable (and the store's tests fail).
    pub(crate) fn fill(&self, chunk: &mut ArrowColumnChunk, path: &Path) -> Result<()> {
        let close = chunk.close_mut();
        let Some(offsets) = close.offset_index.as_ref() else {
            return Err(internal(path, "has no offset index"));
        };
        let rows: usize = self.blocks.iter().map(|b| b.rows).sum();
        if close.rows_written != rows as u64 {
            return Err(internal(path, "was written with another row count"));
        }
        // Page p holds the rows from its first row index to the next page's.
        let starts: Vec<usize> = (offsets.page_locations.iter())
            .map(|p| p.first_row_index as usize)
            .collect();
        if starts.first() != Some(&0) {
            return Err(internal(path, "has no first page"));
        }
        let ends = starts.iter().skip(1).copied().chain([rows]);
        let mut pages: Vec<Span> = Vec::with_capacity(starts.len());
        let mut blocks = self.blocks.iter();
        let mut at = 0usize;
        for end in ends {
            let mut page: Option<Span> = None;
            while at < end {
                let Some(block) = blocks.next() else {
                    return Err(internal(path, "has fewer rows than its pages"));
                };
                at += block.rows;
                page = Some(match page {
                    None => block.span.clone(),
                    Some(p) => p.merge(&block.span),
                });
            }
            match page {
                Some(p) if at == end => pages.push(p),
                // A page boundary inside a block: no statistics (see above).
                Some(_) => return Ok(()),
                None => return Err(internal(path, "has an empty page")),
            }
        }
        // The chunk's statistics are its pages' merged, as the writer merges them.
        let Some(chunk_span) = pages.iter().cloned().reduce(|a, b| a.merge(&b)) else {
            return Err(internal(path, "has no pages"));
        };
        let (index, statistics, bytes) = match chunk_span {
            Span::Key { min, max, bytes } => {
                let stats = ValueStatistics::new(
                    Some(ByteArray::from(min)),
                    Some(ByteArray::from(max)),
                    None,
                    Some(0),
                    false,
                )
                .with_nan_count(None)
                .with_backwards_compatible_min_max(false);
                (key_index(&pages), Statistics::ByteArray(stats), Some(bytes))
            }
            chunk @ Span::F64 { .. } => {
                let Some((min, max, nans)) = chunk.float_extremes() else {
                    return Err(internal(path, "has no pages"));
                };
                let stats = ValueStatistics::new(Some(min), Some(max), None, Some(0), false)
                    .with_nan_count(Some(nans))
                    .with_backwards_compatible_min_max(false);
                (float_index(&pages), Statistics::Double(stats), None)
            }
        };
        close.column_index = Some(index.build().map_err(pq_err(path))?);
        close.metadata = (close.metadata.clone().into_builder())
            .set_statistics(statistics)
            .set_unencoded_byte_array_data_bytes(bytes)
            .build()
            .map_err(pq_err(path))?;
        Ok(())
    }
}

impl Span {
    /// The statistics of this range followed by `next` (one column's blocks are all of its
    /// kind).
    fn merge(self, next: &Span) -> Span {
        match (self, next) {
            (
                Span::Key { min, max, bytes },
                Span::Key {
                    min: lo,
                    max: hi,
                    bytes: more,
                },
            ) => Span::Key {
                min: if *lo < min { lo.clone() } else { min },
                max: if *hi > max { hi.clone() } else { max },
                bytes: bytes + more,
            },
            (
                Span::F64 {
                    numbers,
                    nan_range,
                    nans,
                },
                Span::F64 {
                    numbers: more_numbers,
                    nan_range: more_nans,
                    nans: count,
                },
            ) => Span::F64 {
                numbers: total_order_range(numbers, *more_numbers),
                nan_range: total_order_range(nan_range, *more_nans),
                nans: nans + count,
            },
            (span, _) => span,
        }
    }

    /// A float range's extremes as the writer reports them (of the numbers, or of the NaNs
    /// when there are no numbers) and its NaN count.
    fn float_extremes(&self) -> Option<(f64, f64, u64)> {
        match self {
            Span::F64 {
                numbers,
                nan_range,
                nans,
            } => numbers.or(*nan_range).map(|(lo, hi)| (lo, hi, *nans)),
            Span::Key { .. } => None,
        }
    }
}

/// The union of two (min, max) ranges in IEEE 754 total order.
fn total_order_range(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some((lo, hi)), Some((l2, h2))) => Some((
            if l2.total_cmp(&lo) == Ordering::Less {
                l2
            } else {
                lo
            },
            if h2.total_cmp(&hi) == Ordering::Greater {
                h2
            } else {
                hi
            },
        )),
        (a, b) => a.or(b),
    }
}

/// `job_key`'s column index from its pages.
fn key_index(pages: &[Span]) -> ColumnIndexBuilder {
    let spans: Vec<(&[u8], &[u8])> = (pages.iter())
        .filter_map(|p| match p {
            Span::Key { min, max, .. } => Some((min.as_slice(), max.as_slice())),
            Span::F64 { .. } => None,
        })
        .collect();
    let mut index = ColumnIndexBuilder::new(PhysicalType::BYTE_ARRAY);
    for (min, max) in &spans {
        index.append(false, min.to_vec(), max.to_vec(), 0, None);
    }
    index.set_boundary_order(boundary_order(&spans, |a, b| (a.0.cmp(b.0), a.1.cmp(b.1))));
    index
}

/// A float column's column index from its pages.
fn float_index(pages: &[Span]) -> ColumnIndexBuilder {
    let spans: Vec<(f64, f64, u64)> = pages.iter().filter_map(Span::float_extremes).collect();
    let mut index = ColumnIndexBuilder::new(PhysicalType::DOUBLE);
    for &(min, max, nans) in &spans {
        let nans = i64::try_from(nans).unwrap_or(i64::MAX);
        let (min, max) = (min.to_le_bytes().to_vec(), max.to_le_bytes().to_vec());
        index.append(false, min, max, 0, Some(nans));
    }
    index.set_boundary_order(boundary_order(&spans, |a, b| {
        (a.0.total_cmp(&b.0), a.1.total_cmp(&b.1))
    }));
    index
}

/// The writer's boundary order of pages: ascending unless a page's min or max is below the
/// previous page's, descending unless one is above (`cmp` compares (mins, maxes)).
fn boundary_order<T>(pages: &[T], cmp: impl Fn(&T, &T) -> (Ordering, Ordering)) -> BoundaryOrder {
    let (mut ascending, mut descending) = (true, true);
    for pair in pages.windows(2) {
        let (min, max) = cmp(&pair[0], &pair[1]);
        ascending &= min != Ordering::Greater && max != Ordering::Greater;
        descending &= min != Ordering::Less && max != Ordering::Less;
    }
    match (ascending, descending) {
        (true, _) => BoundaryOrder::ASCENDING,
        (false, true) => BoundaryOrder::DESCENDING,
        (false, false) => BoundaryOrder::UNORDERED,
    }
}

/// The statistics of a block of floats. The common case is one pass of plain comparisons
/// (which skip NaN) and a NaN count; a zero extreme then takes its sign from a second look
/// (total order puts -0 below +0), and the NaNs, if any, their total-order extremes.
fn float_span(values: &[f64]) -> Span {
    let (mut min, mut max, mut nans) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
    for &v in values {
        min = if v < min { v } else { min };
        max = if v > max { v } else { max };
        nans += u64::from(v.is_nan());
    }
    let numbers = (nans as usize != values.len()).then(|| {
        if min == 0.0 {
            let negative = values.iter().any(|v| v.to_bits() == (-0.0f64).to_bits());
            min = if negative { -0.0 } else { 0.0 };
        }
        if max == 0.0 {
            let positive = values.iter().any(|v| v.to_bits() == 0);
            max = if positive { 0.0 } else { -0.0 };
        }
        (min, max)
    });
    let nan_range = if nans == 0 {
        None
    } else {
        (values.iter().copied().filter(|v| v.is_nan()))
            .map(|v| (v, v))
            .reduce(|a, b| total_order_range(Some(a), Some(b)).unwrap_or(a))
    };
    Span::F64 {
        numbers,
        nan_range,
        nans,
    }
}

fn internal(path: &Path, what: &str) -> StoreError {
    StoreError::Internal {
        what: format!(
            "{}: a column whose statistics the store computes {what}",
            path.display()
        ),
    }
}

#[cfg(test)]
mod tests {
    use arrow_array::RecordBatch;
    use parquet::file::reader::{FileReader, SerializedFileReader};

    use crate::record::{CurveRows, SignalRows};
    use crate::rows::TableRow;
    use crate::schema::Table;
    use crate::sink::tests::{arrow_and_split_bytes, ctx, curves};

    /// Curves of `jobs` jobs (0 to 12 trials each) with the keys `key(j)`, in job order.
    fn curves_keyed(jobs: u64, key: impl Fn(u64) -> u128) -> Vec<CurveRows> {
        let mut rows = curves(jobs);
        for (j, r) in rows.iter_mut().enumerate() {
            r.job_key = key(j as u64);
        }
        rows
    }

    /// The pages of each row group of the file at `path` and the boundary order of its job_key
    /// column index.
    fn layout(path: &std::path::Path) -> Vec<(usize, String)> {
        let options = parquet::file::serialized_reader::ReadOptionsBuilder::new()
            .with_page_index()
            .build();
        let file = std::fs::File::open(path).unwrap();
        let reader = SerializedFileReader::new_with_options(file, options).unwrap();
        let meta = reader.metadata();
        (0..meta.num_row_groups())
            .map(|g| {
                let pages = meta.page_index_for_row_group(g);
                let (Some(offsets), Some(index)) = (pages.offset_index(0), pages.column_index(0))
                else {
                    panic!("{}: no page index for job_key", path.display());
                };
                let order = format!("{:?}", index.get_boundary_order());
                (offsets.page_locations().len(), order)
            })
            .collect()
    }

    /// Row groups of several data pages (20,000 rows each), keys ascending, descending and out
    /// of order, batches cut inside runs of one key: the job_key statistics from the runs give
    /// exactly the file the Parquet writer makes with its own (chunk statistics, column index
    /// with the boundary order, unencoded sizes per page).
    #[test]
    fn curves_statistics_from_runs_are_the_writers_over_many_pages() {
        let n = 12_000u64;
        type Key = Box<dyn Fn(u64) -> u128>;
        let orders: [(&str, Key, &str); 3] = [
            (
                "ascending",
                Box::new(|j| u128::from(j) << 64),
                "Some(ASCENDING)",
            ),
            (
                "descending",
                Box::new(move |j| u128::from(n - j) << 64),
                "Some(DESCENDING)",
            ),
            // A permutation: the pages' ranges overlap.
            (
                "unordered",
                Box::new(move |j| u128::from((j * 7919) % n) << 70),
                "Some(UNORDERED)",
            ),
        ];
        for (name, key, order) in orders {
            let rows = curves_keyed(n, key);
            let c = ctx(50_000, 1000);
            let tmp = tempfile::tempdir().unwrap();
            let batches: Vec<RecordBatch> = (rows.chunks(777))
                .map(|r| CurveRows::encode(&c.schemas, r).unwrap())
                .collect();
            let total: usize = batches.iter().map(RecordBatch::num_rows).sum();
            assert!(total > 60_000, "{total} rows");
            let (plain, split) = arrow_and_split_bytes(&c, tmp.path(), Table::Curves, &batches);
            let pages = layout(&tmp.path().join("split.parquet"));
            // Several pages per row group, and a row group of the order meant.
            assert_eq!(pages[0].0, 3, "{name}: {pages:?}");
            assert!(
                pages.iter().any(|(p, o)| *p >= 2 && o == order),
                "{name}: {pages:?}"
            );
            assert!(
                plain == split,
                "{name}: {} against {} bytes",
                split.len(),
                plain.len()
            );
        }
    }

    /// Float statistics where they are subtle: NaN (with payloads and signs) among numbers, a
    /// page of nothing but NaN, signed zeros (total order puts -0 below +0), infinities, and
    /// negative values; row groups of several pages, batches cut inside pages.
    #[test]
    fn float_statistics_are_the_writers_with_nan_infinities_and_signed_zeros() {
        let payload_nan = f64::from_bits(f64::NAN.to_bits() | 1);
        let negative_nan = -f64::NAN;
        // Regions of rows, each longer than a page (about 20,000 rows), so that some pages
        // hold nothing but NaN (the first page of a row group among them).
        let value = |row: usize, norm: u32| -> f64 {
            let x = (row % 97) as f64;
            match (norm, row, row % 7) {
                // Numbers, zeros of both signs, NaNs.
                (0, 0..20_000, 0) => f64::NAN,
                (0, 0..20_000, 1) => -0.0,
                (0, 0..20_000, 2) => 0.0,
                (0, 0..20_000, _) => x + 1.0,
                // Nothing but NaNs, of several payloads and both signs.
                (0, 20_000..70_000, 0) => negative_nan,
                (0, 20_000..70_000, 1) => payload_nan,
                (0, 20_000..70_000, _) => f64::NAN,
                // Only negative zeros and +inf, then only +0.
                (0, 70_000..85_000, 3) => f64::INFINITY,
                (0, 70_000..85_000, _) => -0.0,
                (0, _, _) => 0.0,
                // The second norm: a first page of NaNs, a region of -0, then negative numbers,
                // -inf and NaN.
                (_, 0..25_000, 0) => payload_nan,
                (_, 0..25_000, _) => f64::NAN,
                (_, 25_000..50_000, _) => -0.0,
                (_, _, 0) => f64::NEG_INFINITY,
                (_, _, 1) => negative_nan,
                (_, _, _) => -x,
            }
        };
        let mut rows = curves(16_000);
        let mut row = 0usize;
        for r in rows.iter_mut() {
            for t in 0..r.trials as usize {
                for (norm, errors) in r.errors.iter_mut().enumerate() {
                    errors[t] = value(row, norm as u32);
                }
                row += 1;
            }
        }
        assert!(row > 90_000, "{row} rows");
        for row_group_rows in [100_000, 45_000] {
            let c = ctx(row_group_rows, 1000);
            let tmp = tempfile::tempdir().unwrap();
            let batches: Vec<RecordBatch> = (rows.chunks(1234))
                .map(|r| CurveRows::encode(&c.schemas, r).unwrap())
                .collect();
            let (plain, split) = arrow_and_split_bytes(&c, tmp.path(), Table::Curves, &batches);
            assert!(layout(&tmp.path().join("split.parquet"))[0].0 >= 3);
            assert!(
                plain == split,
                "row groups of {row_group_rows}: {} against {} bytes",
                split.len(),
                plain.len()
            );
        }
    }

    /// The signals table (a row per sample), one row group of several pages.
    #[test]
    fn signals_statistics_from_runs_are_the_writers() {
        let rows: Vec<SignalRows> = (0..300u64)
            .flat_map(|j| {
                (1..=3u32).map(move |trial| {
                    let v: Vec<f64> = (0..40).map(|i| (j * 40 + i) as f64).collect();
                    SignalRows {
                        job_key: (u128::from(j) * 0x9e37_79b9) << 32,
                        trial,
                        t: v.clone(),
                        yd: v.clone(),
                        y: v.clone(),
                        u: v.clone(),
                        e: v,
                    }
                })
            })
            .collect();
        let c = ctx(100_000, 64);
        let tmp = tempfile::tempdir().unwrap();
        let batches: Vec<RecordBatch> = (rows.chunks(50))
            .map(|r| SignalRows::encode(&c.schemas, r).unwrap())
            .collect();
        let (plain, split) = arrow_and_split_bytes(&c, tmp.path(), Table::Signals, &batches);
        let pages = layout(&tmp.path().join("split.parquet"));
        assert_eq!(pages[0].0, 2, "{pages:?}");
        assert!(
            plain == split,
            "{} against {} bytes",
            split.len(),
            plain.len()
        );
    }
}
