//! Rows → Arrow record batches, column by column in schema order. Each table's encoder is the only place
//! that maps record fields onto its columns.

use std::collections::HashMap;
use std::sync::Arc;

use arrow_array::types::Int32Type;
use arrow_array::{
    ArrayRef, BooleanArray, DictionaryArray, Float64Array, Int32Array, Int64Array, RecordBatch,
    StringArray, UInt64Array,
};
use arrow_buffer::{Buffer, OffsetBuffer, ScalarBuffer};
use arrow_schema::SchemaRef;

use crate::error::{Result, StoreError};
use crate::key::{job_key_hex, JobKey};
use crate::record::{CurveRows, JobRow, SignalRows};
use crate::schema::{SignalLayout, Table};

/// Length of a key's hex text.
const KEY_LEN: usize = 32;

fn batch(table: Table, schema: &SchemaRef, columns: Vec<ArrayRef>) -> Result<RecordBatch> {
    RecordBatch::try_new(schema.clone(), columns).map_err(|source| StoreError::Arrow {
        context: format!("building a {table} batch"),
        source,
    })
}

fn dict<'a>(values: impl Iterator<Item = &'a str>) -> ArrayRef {
    opt_dict(values.map(Some))
}

/// A dictionary column of `values` (dictionary in first-appearance order, as Arrow's builder
/// makes it). The values of a jobs batch are mostly runs of one plant, reference or law: a
/// value equal to the previous row's reuses its index without hashing.
fn opt_dict<'a>(values: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    let mut index: HashMap<&str, i32> = HashMap::new();
    let mut dictionary: Vec<&str> = Vec::new();
    let mut last: Option<(&str, i32)> = None;
    let keys: Int32Array = values
        .map(|v| {
            let v = v?;
            if let Some((text, k)) = last {
                if text == v {
                    return Some(k);
                }
            }
            // A batch has at most i32::MAX rows, so at most that many distinct values.
            let k = *index.entry(v).or_insert_with(|| {
                dictionary.push(v);
                (dictionary.len() - 1) as i32
            });
            last = Some((v, k));
            Some(k)
        })
        .collect();
    let values = Arc::new(StringArray::from(dictionary));
    // The keys index `dictionary`, which holds every value they were made from.
    Arc::new(DictionaryArray::<Int32Type>::new(keys, values))
}

fn f64s(values: impl Iterator<Item = Option<f64>>) -> ArrayRef {
    Arc::new(values.collect::<Float64Array>())
}

fn i64s(values: impl Iterator<Item = i64>) -> ArrayRef {
    Arc::new(Int64Array::from_iter_values(values))
}

fn opt_i64s(values: impl Iterator<Item = Option<i64>>) -> ArrayRef {
    Arc::new(values.collect::<Int64Array>())
}

/// Encode `jobs` rows (in the given order) against the study's `jobs` schema.
pub(crate) fn encode_jobs(
    schema: &SchemaRef,
    n_norms: usize,
    rows: &[JobRow],
) -> Result<RecordBatch> {
    let f = |get: fn(&JobRow) -> Option<f64>| f64s(rows.iter().map(get));
    let mut cols: Vec<ArrayRef> = vec![
        repeated_keys(Table::Jobs, rows.iter().map(|r| (r.job_key, 1)), rows.len())?,
        dict(rows.iter().map(|r| r.study.as_str())),
        dict(rows.iter().map(|r| r.plant.as_str())),
        dict(rows.iter().map(|r| r.reference.as_str())),
        dict(rows.iter().map(|r| r.law.as_str())),
        f(|r| r.lp1),
        f(|r| r.ld1),
        f(|r| r.lp2),
        f(|r| r.ld2),
        f(|r| r.lp),
        f(|r| r.ld),
        f(|r| Some(r.dt)),
        i64s(rows.iter().map(|r| i64::from(r.n_samples))),
        i64s(rows.iter().map(|r| i64::from(r.lead))),
        i64s(rows.iter().map(|r| i64::from(r.replicate))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
        f(|r| r.rho_minus),
        f(|r| r.rho_1),
        f(|r| r.rho_2),
        f(|r| r.rho_bar),
        f(|r| r.rho_bar_paper),
        f(|r| r.rho_p_type),
        f(|r| r.spectral_radius),
        Arc::new(
            rows.iter()
                .map(|r| r.theorem_holds)
                .collect::<BooleanArray>(),
        ),
        i64s(rows.iter().map(|r| i64::from(r.trials_run))),
        Arc::new(BooleanArray::from_iter(
            rows.iter().map(|r| Some(r.converged)),
        )),
        opt_i64s(rows.iter().map(|r| r.trials_to_tol.map(i64::from))),
        Arc::new(BooleanArray::from_iter(
            rows.iter().map(|r| Some(r.diverged)),
        )),
        dict(rows.iter().map(|r| r.termination.as_str())),
    ];
    cols.extend((0..n_norms).map(|j| f64s(rows.iter().map(|r| r.final_err[j]))));
    cols.extend((0..n_norms).map(|j| f64s(rows.iter().map(|r| r.best_err[j]))));
    cols.extend([
        f(|r| r.max_ratio),
        opt_i64s(rows.iter().map(|r| r.violations.map(i64::from))),
        opt_i64s(rows.iter().map(|r| r.violations_paper.map(i64::from))),
        opt_dict(rows.iter().map(|r| r.kernel.as_deref())),
        i64s(
            rows.iter()
                .map(|r| i64::try_from(r.wall_us).unwrap_or(i64::MAX)),
        ),
        Arc::new(
            rows.iter()
                .map(|r| r.error.as_deref())
                .collect::<StringArray>(),
        ),
    ]);
    batch(Table::Jobs, schema, cols)
}

/// A `job_key` column repeating each key `count` times: the hex text of a key is formatted once and
/// the value bytes and offsets are filled directly (no per-row builder call).
fn repeated_keys(
    table: Table,
    keys: impl Iterator<Item = (JobKey, usize)>,
    total: usize,
) -> Result<ArrayRef> {
    if total.saturating_mul(KEY_LEN) > i32::MAX as usize {
        return Err(StoreError::InvalidRow {
            job_key: String::new(),
            reason: format!("a {table} batch of {total} rows overflows the job_key column"),
        });
    }
    let mut values: Vec<u8> = Vec::with_capacity(total * KEY_LEN);
    let mut offsets: Vec<i32> = Vec::with_capacity(total + 1);
    offsets.push(0);
    for (key, count) in keys {
        let hex = job_key_hex(key);
        for _ in 0..count {
            values.extend_from_slice(hex.as_bytes());
            offsets.push(values.len() as i32);
        }
    }
    let offsets = OffsetBuffer::new(ScalarBuffer::from(offsets));
    match StringArray::try_new(offsets, Buffer::from_vec(values), None) {
        Ok(keys) => Ok(Arc::new(keys)),
        Err(source) => Err(StoreError::Arrow {
            context: format!("building the job_key column of a {table} batch"),
            source,
        }),
    }
}

/// A `job_key` column repeating each key `count` times, as a dictionary: each run of one key is
/// one dictionary value (its hex text, formatted once), and each row an Int32 index into them.
/// For the batch schemas of [`crate::schema::TableSchemas::batch`]; the Parquet writer turns it
/// into the same Utf8 column as [`repeated_keys`] gives, hashing each value once.
fn repeated_keys_dictionary(
    table: Table,
    keys: impl Iterator<Item = (JobKey, usize)>,
    total: usize,
) -> Result<ArrayRef> {
    let mut values: Vec<u8> = Vec::new();
    let mut offsets: Vec<i32> = vec![0];
    let mut indices: Vec<i32> = Vec::with_capacity(total);
    let mut last: Option<JobKey> = None;
    for (key, count) in keys {
        if last != Some(key) {
            if values.len() + KEY_LEN > i32::MAX as usize {
                return Err(StoreError::InvalidRow {
                    job_key: job_key_hex(key),
                    reason: format!("a {table} batch of {total} rows overflows the job_key column"),
                });
            }
            values.extend_from_slice(job_key_hex(key).as_bytes());
            offsets.push(values.len() as i32);
            last = Some(key);
        }
        // offsets.len() - 2 < values.len() / KEY_LEN <= i32::MAX.
        let index = (offsets.len() - 2) as i32;
        indices.extend(std::iter::repeat_n(index, count));
    }
    let arrow = |source| StoreError::Arrow {
        context: format!("building the job_key column of a {table} batch"),
        source,
    };
    let offsets = OffsetBuffer::new(ScalarBuffer::from(offsets));
    let values = StringArray::try_new(offsets, Buffer::from_vec(values), None).map_err(arrow)?;
    let column = DictionaryArray::<Int32Type>::try_new(Int32Array::from(indices), Arc::new(values))
        .map_err(arrow)?;
    Ok(Arc::new(column))
}

/// Encode curves (each job's trials in order) against the study's `curves` batch schema.
pub(crate) fn encode_curves(
    schema: &SchemaRef,
    n_norms: usize,
    rows: &[CurveRows],
) -> Result<RecordBatch> {
    let total: usize = rows.iter().map(|c| c.trials as usize).sum();
    let keys = repeated_keys_dictionary(
        Table::Curves,
        rows.iter().map(|c| (c.job_key, c.trials as usize)),
        total,
    )?;
    let mut trials: Vec<i64> = Vec::with_capacity(total);
    for c in rows {
        trials.extend(1..=i64::from(c.trials));
    }
    let mut cols: Vec<ArrayRef> = vec![keys, Arc::new(Int64Array::from(trials))];
    for j in 0..n_norms {
        let mut values: Vec<f64> = Vec::with_capacity(total);
        for c in rows {
            values.extend_from_slice(&c.errors[j]);
        }
        cols.push(Arc::new(Float64Array::from(values)));
    }
    batch(Table::Curves, schema, cols)
}

/// Encode recorded signals (sample-major channels) against the study's `signals` batch schema.
pub(crate) fn encode_signals(
    schema: &SchemaRef,
    layout: SignalLayout,
    rows: &[SignalRows],
) -> Result<RecordBatch> {
    let total: usize = rows.iter().map(|s| s.t.len()).sum();
    let keys = repeated_keys_dictionary(
        Table::Signals,
        rows.iter().map(|s| (s.job_key, s.t.len())),
        total,
    )?;
    let mut trials = Vec::with_capacity(total);
    for s in rows {
        trials.extend(std::iter::repeat_n(i64::from(s.trial), s.t.len()));
    }
    let mut cols: Vec<ArrayRef> = vec![
        keys,
        Arc::new(Int64Array::from(trials)),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().flat_map(|s| s.t.iter().copied()),
        )),
    ];
    let channel = |get: fn(&SignalRows) -> &Vec<f64>, channels: usize, c: usize| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().flat_map(
            move |s| get(s).iter().skip(c).step_by(channels).copied(),
        )))
    };
    for (get, channels) in [
        (
            (|s: &SignalRows| &s.yd) as fn(&SignalRows) -> &Vec<f64>,
            layout.outputs,
        ),
        (|s: &SignalRows| &s.y, layout.outputs),
        (|s: &SignalRows| &s.u, layout.inputs),
        (|s: &SignalRows| &s.e, layout.outputs),
    ] {
        cols.extend((0..channels).map(|c| channel(get, channels, c)));
    }
    batch(Table::Signals, schema, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{NormSet, SignalLayout, TableSchemas};
    use arrow_array::cast::AsArray;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;
    use parquet::file::properties::WriterProperties;

    /// The dictionary columns are the ones Arrow's builder makes (same values in the same order,
    /// same keys, same nulls), whatever the runs and repeats.
    #[test]
    fn dictionary_columns_equal_arrows_builder() {
        let cases: [&[Option<&str>]; 5] = [
            &[],
            &[None, None],
            &[
                Some("a"),
                Some("a"),
                Some("b"),
                Some("a"),
                None,
                Some("b"),
                Some("c"),
            ],
            &[
                Some(""),
                None,
                Some(""),
                Some("x"),
                Some("x"),
                None,
                Some(""),
            ],
            &[Some("e3"); 9],
        ];
        for values in cases {
            let ours = opt_dict(values.iter().copied());
            let arrows: DictionaryArray<Int32Type> = values.iter().copied().collect();
            let ours = ours.as_dictionary::<Int32Type>();
            assert_eq!(ours.keys(), arrows.keys(), "{values:?}");
            assert_eq!(
                ours.values().as_string::<i32>(),
                arrows.values().as_string::<i32>(),
                "{values:?}"
            );
        }
    }

    /// Parquet bytes of `batch` written under the file schema `schema` (zstd, dictionaries on).
    fn parquet_bytes(schema: &SchemaRef, batch: &RecordBatch) -> Vec<u8> {
        let props = WriterProperties::builder()
            .set_compression(parquet::basic::Compression::ZSTD(Default::default()))
            .set_dictionary_enabled(true)
            .build();
        let mut out = Vec::new();
        let mut w = ArrowWriter::try_new(&mut out, schema.clone(), Some(props)).unwrap();
        w.write(batch).unwrap();
        w.close().unwrap();
        out
    }

    #[test]
    fn dictionary_keys_write_the_bytes_of_plain_keys() {
        let schemas = TableSchemas::new(NormSet::new(["l1", "linf"]).unwrap(), SignalLayout::SISO);
        // Jobs of 0 to 6 trials, one key repeated in two separate runs (a dictionary value twice).
        let mut rows: Vec<CurveRows> = (0..40u32)
            .map(|j| CurveRows {
                job_key: u128::from(j % 37).wrapping_mul(0x9e37_79b9_7f4a_7c15_f39c_c060_5ced_c834),
                trials: j % 7,
                errors: (0..2)
                    .map(|k| {
                        (0..j % 7)
                            .map(|t| f64::from((2 * t + k) * j) / 3.0)
                            .collect()
                    })
                    .collect(),
            })
            .collect();
        rows.sort_by_key(|c| c.job_key);
        let dict = encode_curves(schemas.batch(Table::Curves), 2, &rows).unwrap();
        assert!(matches!(
            dict.column(0).data_type(),
            arrow_schema::DataType::Dictionary(_, _)
        ));
        let total: usize = rows.iter().map(|c| c.trials as usize).sum();
        let plain_keys = repeated_keys(
            Table::Curves,
            rows.iter().map(|c| (c.job_key, c.trials as usize)),
            total,
        )
        .unwrap();
        let mut columns = dict.columns().to_vec();
        columns[0] = plain_keys;
        let plain = RecordBatch::try_new(schemas.curves.clone(), columns).unwrap();
        let bytes = parquet_bytes(&schemas.curves, &dict);
        assert_eq!(bytes, parquet_bytes(&schemas.curves, &plain));
        // Read back: a Utf8 job_key with every row's key.
        let mut file = tempfile::tempfile().unwrap();
        std::io::Write::write_all(&mut file, &bytes).unwrap();
        let back = ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        let keys = back.column(0).as_string::<i32>();
        let expected: Vec<String> = rows
            .iter()
            .flat_map(|c| std::iter::repeat_n(job_key_hex(c.job_key), c.trials as usize))
            .collect();
        assert_eq!(
            keys.iter().map(|k| k.unwrap()).collect::<Vec<_>>(),
            expected
        );
    }
}
