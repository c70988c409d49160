//! Arrow record batches → rows: the inverse of `encode`, used by the reader and by the round-trip tests
//! (merges move the batches' columns without decoding them: `merge.rs`). Curves and signals are reassembled per job (and trial)
//! across batch boundaries.

use std::collections::VecDeque;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int32Type, Int64Type, UInt64Type};
use arrow_array::{Array, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};

use crate::key::{parse_job_key_hex, JobKey};
use crate::record::{CurveRows, JobRow, SignalRows};
use crate::schema::SignalLayout;

/// Why a batch could not be decoded (turned into [`crate::StoreError::BadPart`] with the file's path).
pub type DecodeResult<T> = std::result::Result<T, String>;

fn f64_at(a: &Float64Array, i: usize) -> Option<f64> {
    a.is_valid(i).then(|| a.value(i))
}

fn i64_at(a: &Int64Array, i: usize) -> Option<i64> {
    a.is_valid(i).then(|| a.value(i))
}

fn bool_at(a: &BooleanArray, i: usize) -> Option<bool> {
    a.is_valid(i).then(|| a.value(i))
}

fn to_u32(v: i64, what: &str) -> DecodeResult<u32> {
    u32::try_from(v).map_err(|_| format!("{what} = {v} is out of range"))
}

/// Parse a key, caching the last text (keys repeat over consecutive curve and signal rows).
struct KeyCache {
    text: String,
    key: JobKey,
}

impl KeyCache {
    fn new() -> Self {
        Self {
            text: String::new(),
            key: 0,
        }
    }

    fn get(&mut self, text: &str) -> DecodeResult<JobKey> {
        if self.text != text {
            self.key = parse_job_key_hex(text).map_err(|e| e.to_string())?;
            self.text.clear();
            self.text.push_str(text);
        }
        Ok(self.key)
    }
}

/// Typed column accessors over a batch whose schema was checked against the expected one.
struct Cols<'a>(&'a RecordBatch);

impl<'a> Cols<'a> {
    fn str(&self, i: usize) -> &'a StringArray {
        self.0.column(i).as_string::<i32>()
    }
    fn f64(&self, i: usize) -> &'a Float64Array {
        self.0.column(i).as_primitive::<Float64Type>()
    }
    fn i64(&self, i: usize) -> &'a Int64Array {
        self.0.column(i).as_primitive::<Int64Type>()
    }
    fn bool(&self, i: usize) -> &'a BooleanArray {
        self.0.column(i).as_boolean()
    }
    /// Dictionary text column as an owned value per row (`None` for null).
    fn dict_text(&self, i: usize) -> Vec<Option<String>> {
        let d = self.0.column(i).as_dictionary::<Int32Type>();
        let values = d.values().as_string::<i32>();
        d.keys()
            .iter()
            .map(|k| k.map(|k| values.value(k as usize).to_string()))
            .collect()
    }
}

/// Decode one batch of the `jobs` table.
#[allow(clippy::needless_range_loop)] // row i of ~40 column arrays
pub(crate) fn decode_jobs(
    batch: &RecordBatch,
    n_norms: usize,
    out: &mut VecDeque<JobRow>,
) -> DecodeResult<()> {
    let c = Cols(batch);
    let key = c.str(0);
    let [study, plant, reference, law] = [1, 2, 3, 4].map(|i| c.dict_text(i));
    let gains: Vec<&Float64Array> = (5..11).map(|i| c.f64(i)).collect();
    let dt = c.f64(11);
    let [n_samples, lead, replicate] = [12, 13, 14].map(|i| c.i64(i));
    let seed = batch.column(15).as_primitive::<UInt64Type>();
    let bounds: Vec<&Float64Array> = (16..23).map(|i| c.f64(i)).collect();
    let theorem_holds = c.bool(23);
    let trials_run = c.i64(24);
    let converged = c.bool(25);
    let trials_to_tol = c.i64(26);
    let diverged = c.bool(27);
    let termination = c.dict_text(28);
    let finals: Vec<&Float64Array> = (29..29 + n_norms).map(|i| c.f64(i)).collect();
    let bests: Vec<&Float64Array> = (29 + n_norms..29 + 2 * n_norms).map(|i| c.f64(i)).collect();
    let tail = 29 + 2 * n_norms;
    let max_ratio = c.f64(tail);
    let violations = c.i64(tail + 1);
    let violations_paper = c.i64(tail + 2);
    let kernel = c.dict_text(tail + 3);
    let wall_us = c.i64(tail + 4);
    let error = c.str(tail + 5);
    let text = |col: &[Option<String>], i: usize, name: &str| {
        col[i]
            .clone()
            .ok_or_else(|| format!("null {name} in row {i}"))
    };
    let opt_u32 =
        |a: &Int64Array, i: usize, name: &str| i64_at(a, i).map(|v| to_u32(v, name)).transpose();
    for i in 0..batch.num_rows() {
        out.push_back(JobRow {
            job_key: parse_job_key_hex(key.value(i)).map_err(|e| e.to_string())?,
            study: text(&study, i, "study")?,
            plant: text(&plant, i, "plant")?,
            reference: text(&reference, i, "reference")?,
            law: text(&law, i, "law")?,
            lp1: f64_at(gains[0], i),
            ld1: f64_at(gains[1], i),
            lp2: f64_at(gains[2], i),
            ld2: f64_at(gains[3], i),
            lp: f64_at(gains[4], i),
            ld: f64_at(gains[5], i),
            dt: dt.value(i),
            n_samples: to_u32(n_samples.value(i), "n_samples")?,
            lead: to_u32(lead.value(i), "lead")?,
            replicate: to_u32(replicate.value(i), "replicate")?,
            seed: seed.value(i),
            rho_minus: f64_at(bounds[0], i),
            rho_1: f64_at(bounds[1], i),
            rho_2: f64_at(bounds[2], i),
            rho_bar: f64_at(bounds[3], i),
            rho_bar_paper: f64_at(bounds[4], i),
            rho_p_type: f64_at(bounds[5], i),
            spectral_radius: f64_at(bounds[6], i),
            theorem_holds: bool_at(theorem_holds, i),
            trials_run: to_u32(trials_run.value(i), "trials_run")?,
            converged: converged.value(i),
            trials_to_tol: opt_u32(trials_to_tol, i, "trials_to_tol")?,
            diverged: diverged.value(i),
            termination: text(&termination, i, "termination")?,
            final_err: finals.iter().map(|a| f64_at(a, i)).collect(),
            best_err: bests.iter().map(|a| f64_at(a, i)).collect(),
            max_ratio: f64_at(max_ratio, i),
            violations: opt_u32(violations, i, "violations")?,
            violations_paper: opt_u32(violations_paper, i, "violations_paper")?,
            kernel: kernel[i].clone(),
            wall_us: u64::try_from(wall_us.value(i))
                .map_err(|_| format!("negative wall_us in row {i}"))?,
            error: error.is_valid(i).then(|| error.value(i).to_string()),
        });
    }
    Ok(())
}

/// Reassembles per-job curves from `curves` batches (rows of a job are consecutive, trials 1, 2, ...).
pub struct CurveAssembler {
    n_norms: usize,
    keys: KeyCache,
    current: Option<CurveRows>,
}

impl CurveAssembler {
    /// An assembler for a study recording `n_norms` norms.
    pub(crate) fn new(n_norms: usize) -> Self {
        Self {
            n_norms,
            keys: KeyCache::new(),
            current: None,
        }
    }

    /// Decode a batch; completed curves are appended to `out`.
    pub(crate) fn push(
        &mut self,
        batch: &RecordBatch,
        out: &mut VecDeque<CurveRows>,
    ) -> DecodeResult<()> {
        let c = Cols(batch);
        let key = c.str(0);
        let trial = c.i64(1);
        let errs: Vec<&Float64Array> = (0..self.n_norms).map(|j| c.f64(2 + j)).collect();
        for i in 0..batch.num_rows() {
            let k = self.keys.get(key.value(i))?;
            if self.current.as_ref().is_some_and(|cur| cur.job_key != k) {
                out.extend(self.current.take());
            }
            let cur = self.current.get_or_insert_with(|| CurveRows::new(k));
            let t = trial.value(i);
            if t != i64::from(cur.trials) + 1 {
                return Err(format!(
                    "job {} has trial {t} after trial {} (curves must list trials 1, 2, ... consecutively)",
                    key.value(i),
                    cur.trials
                ));
            }
            if cur.errors.is_empty() {
                cur.errors = vec![Vec::new(); self.n_norms];
            }
            cur.trials += 1;
            for (norm, a) in cur.errors.iter_mut().zip(&errs) {
                norm.push(a.value(i));
            }
        }
        Ok(())
    }

    /// Emit the last curve.
    pub(crate) fn finish(&mut self, out: &mut VecDeque<CurveRows>) {
        out.extend(self.current.take());
    }
}

/// Reassembles per-(job, trial) signals from `signals` batches.
pub struct SignalAssembler {
    layout: SignalLayout,
    keys: KeyCache,
    current: Option<SignalRows>,
}

impl SignalAssembler {
    /// An assembler for a study with signal channels `layout`.
    pub(crate) fn new(layout: SignalLayout) -> Self {
        Self {
            layout,
            keys: KeyCache::new(),
            current: None,
        }
    }

    /// Decode a batch; completed trials are appended to `out`.
    pub(crate) fn push(
        &mut self,
        batch: &RecordBatch,
        out: &mut VecDeque<SignalRows>,
    ) -> DecodeResult<()> {
        let c = Cols(batch);
        let key = c.str(0);
        let trial = c.i64(1);
        let t = c.f64(2);
        let (p, m) = (self.layout.outputs, self.layout.inputs);
        let cols: Vec<&Float64Array> = (3..3 + 3 * p + m).map(|i| c.f64(i)).collect();
        let (yd, rest) = cols.split_at(p);
        let (y, rest) = rest.split_at(p);
        let (u, e) = rest.split_at(m);
        for i in 0..batch.num_rows() {
            let k = self.keys.get(key.value(i))?;
            let tr = to_u32(trial.value(i), "trial")?;
            if self
                .current
                .as_ref()
                .is_some_and(|cur| cur.job_key != k || cur.trial != tr)
            {
                out.extend(self.current.take());
            }
            let cur = self.current.get_or_insert_with(|| SignalRows {
                job_key: k,
                trial: tr,
                ..Default::default()
            });
            cur.t.push(t.value(i));
            cur.yd.extend(yd.iter().map(|a| a.value(i)));
            cur.y.extend(y.iter().map(|a| a.value(i)));
            cur.u.extend(u.iter().map(|a| a.value(i)));
            cur.e.extend(e.iter().map(|a| a.value(i)));
        }
        Ok(())
    }

    /// Emit the last trial.
    pub(crate) fn finish(&mut self, out: &mut VecDeque<SignalRows>) {
        out.extend(self.current.take());
    }
}
