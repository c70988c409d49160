//! The `job_key` statistics of a `curves` or `signals` column chunk, from the runs of the
//! column's dictionary keys.
//!
//! Those tables repeat a job's key on every row (a dictionary column with one value per run of
//! a key, see [`crate::schema::batch_schema`]). The Parquet writer's own statistics compare
//! every row's string with the running minimum and maximum: two `memcmp`s per row, about 46 M
//! of bench-e3's 1.67 G instructions for its 500,000 curve rows, and more for signals (a row per
//! sample). The same statistics need one comparison per run. So the column is written with
//! the writer's statistics off ([`crate::part::properties`]), and [`KeyRuns::fill`] then gives
//! its chunk what the writer would have given it: the chunk's minimum, maximum, null count and
//! unencoded size, and the column index (each page's minimum and maximum, the boundary order).
//! The offset index, with each page's unencoded size, the writer makes either way. The file is byte for byte the one the writer makes with its own
//! statistics (tested).

use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::Int32Type;
use arrow_array::{Array, ArrayRef};
use parquet::arrow::arrow_writer::ArrowColumnChunk;
use parquet::basic::{BoundaryOrder, Type as PhysicalType};
use parquet::data_type::ByteArray;
use parquet::file::metadata::ColumnIndexBuilder;
use parquet::file::statistics::{Statistics, ValueStatistics};

use crate::error::{pq_err, Result, StoreError};

/// The writer's default truncation of min/max values, in statistics and in the column index.
/// Job keys (32 hex digits) are shorter, so nothing is truncated; a longer value is refused
/// rather than given statistics that would differ from the writer's.
const TRUNCATE_LENGTH: usize = 64;

/// The `job_key` columns of one row group's batches, in order, kept (reference-counted, not
/// copied) until its chunk is closed.
#[derive(Default)]
pub(crate) struct KeyRuns {
    columns: Vec<ArrayRef>,
    rows: usize,
}

/// The minimum, maximum and unencoded bytes of a range of rows.
struct Span<'a> {
    min: &'a [u8],
    max: &'a [u8],
    bytes: i64,
}

impl<'a> Span<'a> {
    fn add(&mut self, value: &'a [u8], count: usize) {
        self.min = self.min.min(value);
        self.max = self.max.max(value);
        self.bytes += (value.len() * count) as i64;
    }
}

impl KeyRuns {
    /// Keep a batch's `job_key` column.
    pub(crate) fn push(&mut self, column: &ArrayRef) {
        self.rows += column.len();
        self.columns.push(column.clone());
    }

    /// The runs of equal keys, in row order: (key bytes, rows). A run never spans two batches.
    fn runs(&self, path: &Path) -> Result<Vec<(&[u8], usize)>> {
        let mut runs: Vec<(&[u8], usize)> = Vec::new();
        for column in &self.columns {
            let Some(dict) = column.as_dictionary_opt::<Int32Type>() else {
                return Err(internal(path, "is not an Int32 dictionary"));
            };
            let Some(values) = dict.values().as_string_opt::<i32>() else {
                return Err(internal(path, "has no string dictionary"));
            };
            if dict.keys().null_count() > 0 || values.null_count() > 0 {
                return Err(internal(path, "holds a null"));
            }
            let mut last = None;
            for &k in dict.keys().values().iter() {
                if last == Some(k) {
                    if let Some(run) = runs.last_mut() {
                        run.1 += 1;
                    }
                    continue;
                }
                let Some(i) = usize::try_from(k).ok().filter(|&i| i < values.len()) else {
                    return Err(internal(path, "has a key outside its dictionary"));
                };
                let value = values.value(i).as_bytes();
                if value.len() > TRUNCATE_LENGTH {
                    return Err(internal(path, "holds a value longer than 64 bytes"));
                }
                runs.push((value, 1));
                last = Some(k);
            }
        }
        Ok(runs)
    }

    /// Give the `job_key` chunk (written with the writer's statistics off) the statistics and
    /// page index the writer computes for a required string column.
    pub(crate) fn fill(&self, chunk: &mut ArrowColumnChunk, path: &Path) -> Result<()> {
        let runs = self.runs(path)?;
        let close = chunk.close_mut();
        let Some(offsets) = close.offset_index.as_ref() else {
            return Err(internal(path, "has no offset index"));
        };
        if close.rows_written != self.rows as u64 {
            return Err(internal(path, "was written with another row count"));
        }
        // Page p holds the rows from its first row index to the next page's.
        let starts: Vec<usize> = (offsets.page_locations.iter())
            .map(|p| p.first_row_index as usize)
            .collect();
        let mut pages: Vec<Span<'_>> = Vec::with_capacity(starts.len());
        let mut runs = runs.into_iter().peekable();
        for (p, &start) in starts.iter().enumerate() {
            let end = starts.get(p + 1).copied().unwrap_or(self.rows);
            let mut left = end.saturating_sub(start);
            let mut span: Option<Span<'_>> = None;
            while left > 0 {
                let Some((value, count)) = runs.peek_mut() else {
                    return Err(internal(path, "has fewer rows than its pages"));
                };
                let take = (*count).min(left);
                let s = span.get_or_insert(Span {
                    min: value,
                    max: value,
                    bytes: 0,
                });
                s.add(value, take);
                *count -= take;
                left -= take;
                if *count == 0 {
                    runs.next();
                }
            }
            match span {
                Some(s) => pages.push(s),
                None => return Err(internal(path, "has an empty page")),
            }
        }
        if runs.next().is_some() {
            return Err(internal(path, "has more rows than its pages"));
        }
        let Some(first) = pages.first() else {
            return Err(internal(path, "has no pages"));
        };
        let mut chunk_span = Span {
            min: first.min,
            max: first.max,
            bytes: 0,
        };
        // The writer's boundary order: ascending unless a page's min or max is below the
        // previous page's, descending unless one is above.
        let (mut ascending, mut descending) = (true, true);
        let mut index = ColumnIndexBuilder::new(PhysicalType::BYTE_ARRAY);
        for (p, page) in pages.iter().enumerate() {
            if let Some(prev) = p.checked_sub(1).map(|q| &pages[q]) {
                ascending &= !(prev.min > page.min || prev.max > page.max);
                descending &= !(page.min > prev.min || page.max > prev.max);
            }
            chunk_span.min = chunk_span.min.min(page.min);
            chunk_span.max = chunk_span.max.max(page.max);
            chunk_span.bytes += page.bytes;
            index.append(false, page.min.to_vec(), page.max.to_vec(), 0, None);
        }
        index.set_boundary_order(match (ascending, descending) {
            (true, _) => BoundaryOrder::ASCENDING,
            (false, true) => BoundaryOrder::DESCENDING,
            (false, false) => BoundaryOrder::UNORDERED,
        });
        close.column_index = Some(index.build().map_err(pq_err(path))?);
        let statistics = ValueStatistics::new(
            Some(ByteArray::from(chunk_span.min.to_vec())),
            Some(ByteArray::from(chunk_span.max.to_vec())),
            None,
            Some(0),
            false,
        )
        .with_nan_count(None)
        .with_backwards_compatible_min_max(false);
        close.metadata = (close.metadata.clone().into_builder())
            .set_statistics(Statistics::ByteArray(statistics))
            .set_unencoded_byte_array_data_bytes(Some(chunk_span.bytes))
            .build()
            .map_err(pq_err(path))?;
        Ok(())
    }
}

fn internal(path: &Path, what: &str) -> StoreError {
    StoreError::Internal {
        what: format!("{}: the job_key column {what}", path.display()),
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
