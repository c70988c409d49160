//! Job identity: a BLAKE3 hash (first 128 bits) of a canonical serialisation of the resolved
//! job, and the seeds derived from it.
//!
//! Canonical form: a tree of maps (keys sorted), lists, floats (the IEEE bit pattern after
//! type resolution, so `1` and `1.0` agree; -0.0 written as 0.0; NaN and inf are rejected by
//! validation), unsigned integers, strings and 32-byte sub-digests, each with a type tag and
//! length prefix. Components that stay fixed across many jobs (plant, reference, run
//! settings) are hashed once and enter the job's map as their digest, which is itself a
//! function of their canonical form only. Names, labels, paths, output settings, the kernel
//! choice, shard and thread count are never hashed; [`SEMANTICS_VERSION`] always is.

use std::fmt;
use std::str::FromStr;

use crate::law::{GainName, Gains, LawKind};
use crate::plant::{Matrix, PlantModel, PlantPoint, Sampling};
use crate::reference::{Reference, Signal, SineTerm};
use crate::settings::{E0Convention, InitialInput, Lead, PNorm, Perturbation, RunSettings};

/// Bump this by hand whenever a change in numerics or in what a job means should make
/// every existing result stale (it is part of every key).
pub const SEMANTICS_VERSION: u64 = 1;

/// A job's stable identity: the first 128 bits of the BLAKE3 hash of its canonical form.
/// Displayed as 32 lowercase hex digits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JobKey(pub u128);

impl JobKey {
    /// The key as 16 big-endian bytes (the hex display's byte order).
    pub fn to_bytes(self) -> [u8; 16] {
        self.0.to_be_bytes()
    }

    /// A key from 16 big-endian bytes.
    pub fn from_bytes(b: [u8; 16]) -> Self {
        JobKey(u128::from_be_bytes(b))
    }
}

impl fmt::Display for JobKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

/// A job key that is not 32 hex digits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid job key `{0}`: expected 32 hexadecimal digits")]
pub struct ParseJobKeyError(pub String);

impl FromStr for JobKey {
    type Err = ParseJobKeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.len() != 32 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(ParseJobKeyError(s.to_owned()));
        }
        u128::from_str_radix(s, 16)
            .map(JobKey)
            .map_err(|_| ParseJobKeyError(s.to_owned()))
    }
}

/// A 32-byte digest of a component's canonical form.
pub type Digest = [u8; 32];

/// Writer of the canonical byte form.
pub(crate) struct Canon {
    buf: Vec<u8>,
}

impl Canon {
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(256),
        }
    }
    pub fn map(&mut self, n: usize) {
        self.buf.push(b'M');
        self.buf.extend_from_slice(&(n as u64).to_le_bytes());
    }
    pub fn key(&mut self, k: &str) {
        self.buf.push(b'K');
        self.buf.extend_from_slice(&(k.len() as u64).to_le_bytes());
        self.buf.extend_from_slice(k.as_bytes());
    }
    pub fn list(&mut self, n: usize) {
        self.buf.push(b'L');
        self.buf.extend_from_slice(&(n as u64).to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        let v = if v == 0.0 { 0.0 } else { v };
        let bits = if v.is_nan() {
            f64::NAN.to_bits()
        } else {
            v.to_bits()
        };
        self.buf.push(b'F');
        self.buf.extend_from_slice(&bits.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.buf.push(b'U');
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn str(&mut self, s: &str) {
        self.buf.push(b'S');
        self.buf.extend_from_slice(&(s.len() as u64).to_le_bytes());
        self.buf.extend_from_slice(s.as_bytes());
    }
    pub fn digest(&mut self, d: &Digest) {
        self.buf.push(b'H');
        self.buf.extend_from_slice(d);
    }
    pub fn none(&mut self) {
        self.buf.push(b'N');
    }
    pub fn f64_list(&mut self, v: &[f64]) {
        self.list(v.len());
        for x in v {
            self.f64(*x);
        }
    }
    pub fn matrix(&mut self, m: &Matrix) {
        self.map(3);
        self.key("cols");
        self.u64(m.cols as u64);
        self.key("data");
        self.f64_list(&m.data);
        self.key("rows");
        self.u64(m.rows as u64);
    }
    pub fn finish(&self) -> Digest {
        *blake3::hash(&self.buf).as_bytes()
    }
    #[cfg(test)]
    pub fn bytes(&self) -> &[u8] {
        &self.buf
    }
}

/// Digest of a plant point: its model (kind, matrices, dt of a discrete model) and x0. The
/// plant's name and how it was written (transfer function, family) do not enter.
pub fn plant_digest(p: &PlantPoint) -> Digest {
    let mut c = Canon::new();
    c.map(2);
    c.key("model");
    match &p.model {
        PlantModel::Continuous(ss) => {
            c.map(5);
            c.key("a");
            c.matrix(&ss.a);
            c.key("b");
            c.matrix(&ss.b);
            c.key("c");
            c.matrix(&ss.c);
            c.key("d");
            c.matrix(&ss.d);
            c.key("time");
            c.str("continuous");
        }
        PlantModel::Discrete { ss, dt } => {
            c.map(6);
            c.key("a");
            c.matrix(&ss.a);
            c.key("b");
            c.matrix(&ss.b);
            c.key("c");
            c.matrix(&ss.c);
            c.key("d");
            c.matrix(&ss.d);
            c.key("dt");
            c.f64(*dt);
            c.key("time");
            c.str("discrete");
        }
        PlantModel::Markov(mk) => {
            c.map(4);
            c.key("dt");
            c.f64(mk.dt);
            c.key("markov");
            c.matrix(&mk.blocks);
            c.key("outputs");
            c.u64(mk.outputs as u64);
            c.key("time");
            c.str("markov");
        }
    }
    c.key("x0");
    c.f64_list(&p.x0);
    c.finish()
}

fn sine_term(c: &mut Canon, t: &SineTerm) {
    c.map(3);
    c.key("amplitude");
    c.f64(t.amplitude);
    c.key("omega");
    c.f64(t.omega);
    c.key("phase");
    c.f64(t.phase);
}

/// Digest of a reference's canonical parameters (closed forms) or loaded samples (data).
/// Its name and file path do not enter. A one-term sum of sines is a sine; a ramp is a
/// polynomial.
pub fn reference_digest(r: &Reference) -> Digest {
    let mut c = Canon::new();
    c.map(2);
    c.key("output");
    match r.output {
        Some(o) => c.u64(o as u64),
        None => c.none(),
    }
    c.key("signal");
    match &r.signal {
        Signal::Sine { term, offset } => sum_of_sines(&mut c, std::slice::from_ref(term), *offset),
        Signal::SumOfSines { terms, offset } => sum_of_sines(&mut c, terms, *offset),
        Signal::PiecewiseConstant {
            breakpoints,
            values,
        } => {
            c.map(3);
            c.key("breakpoints");
            c.f64_list(breakpoints);
            c.key("kind");
            c.str("piecewise-constant");
            c.key("values");
            c.f64_list(values);
        }
        Signal::Polynomial { coefficients } => {
            // trailing zero coefficients do not change the signal
            let n = coefficients
                .iter()
                .rposition(|v| *v != 0.0)
                .map_or(0, |i| i + 1);
            c.map(2);
            c.key("coefficients");
            c.f64_list(&coefficients[..n]);
            c.key("kind");
            c.str("polynomial");
        }
        Signal::Data { columns, .. } => {
            c.map(2);
            c.key("columns");
            c.list(columns.len());
            for col in columns.iter() {
                c.f64_list(col);
            }
            c.key("kind");
            c.str("samples");
        }
    }
    c.finish()
}

fn sum_of_sines(c: &mut Canon, terms: &[SineTerm], offset: f64) {
    c.map(3);
    c.key("kind");
    c.str("sines");
    c.key("offset");
    c.f64(offset);
    c.key("terms");
    c.list(terms.len());
    for t in terms {
        sine_term(c, t);
    }
}

fn pnorm(c: &mut Canon, p: PNorm) {
    match p {
        PNorm::P(p) => c.f64(p),
        PNorm::Inf => c.str("inf"),
    }
}

/// Digest of the run settings (everything in `[run]`).
pub fn run_digest(r: &RunSettings) -> Digest {
    let mut c = Canon::new();
    c.map(10);
    c.key("divergence");
    c.f64(r.divergence);
    c.key("e0");
    c.str(match r.e0 {
        E0Convention::E1 => "e1",
        E0Convention::Zero => "zero",
    });
    c.key("initial_input");
    match &r.initial_input {
        InitialInput::Constant(v) => c.f64(*v),
        InitialInput::PerInput(v) => c.f64_list(v),
    }
    c.key("lambdas");
    c.f64_list(&r.lambdas);
    c.key("lead");
    match r.lead {
        Lead::Auto => c.str("auto"),
        Lead::Samples(n) => c.u64(u64::from(n)),
    }
    c.key("max_trials");
    c.u64(u64::from(r.max_trials));
    c.key("norms");
    c.list(r.norms.len());
    for p in &r.norms {
        pnorm(&mut c, *p);
    }
    c.key("stop_on_tolerance");
    c.u64(u64::from(r.stop_on_tolerance));
    c.key("tolerance");
    c.f64(r.tolerance);
    c.key("tolerance_norm");
    pnorm(&mut c, r.tolerance_norm);
    c.finish()
}

/// Everything of one job that enters its key, as digests and values.
pub(crate) struct KeyParts<'a> {
    pub plant: &'a Digest,
    pub sampling: Sampling,
    pub reference: &'a Digest,
    pub law: LawKind,
    pub gains: &'a Gains,
    pub run: &'a Digest,
    pub perturbation: &'a Perturbation,
    pub replicate: u32,
}

/// The canonical form of a job (top-level keys in sorted order).
pub(crate) fn job_canon(p: &KeyParts<'_>) -> Canon {
    let mut c = Canon::new();
    c.map(9);
    c.key("gains");
    let mut present: Vec<(&str, f64)> = GainName::ALL
        .iter()
        .filter_map(|g| p.gains.get(*g).map(|v| (g.name(), v)))
        .collect();
    present.sort_by(|a, b| a.0.cmp(b.0));
    c.map(present.len());
    for (k, v) in present {
        c.key(k);
        c.f64(v);
    }
    c.key("law");
    c.str(p.law.name());
    c.key("perturbation");
    if p.perturbation.is_active() {
        c.map(3);
        c.key("noise_sigma");
        c.f64(p.perturbation.noise_sigma);
        c.key("seed");
        c.u64(p.perturbation.seed.unwrap_or(0));
        c.key("x0_sigma");
        c.f64(p.perturbation.x0_sigma);
    } else {
        c.none();
    }
    c.key("plant");
    c.digest(p.plant);
    c.key("reference");
    c.digest(p.reference);
    c.key("replicate");
    c.u64(u64::from(p.replicate));
    c.key("run");
    c.digest(p.run);
    c.key("sampling");
    c.map(2);
    c.key("dt");
    c.f64(p.sampling.dt);
    c.key("n_samples");
    c.u64(p.sampling.n_samples as u64);
    c.key("semantics");
    c.u64(SEMANTICS_VERSION);
    c
}

/// The key of a job.
pub(crate) fn job_key(p: &KeyParts<'_>) -> JobKey {
    let d = job_canon(p).finish();
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    JobKey(u128::from_be_bytes(b))
}

/// The random seed of a job: from the perturbation seed (else 0), the job key and the
/// replicate number.
pub fn job_seed(base: u64, key: JobKey, replicate: u32) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(b"ilc-sweep job seed v1");
    h.update(&base.to_le_bytes());
    h.update(&key.0.to_le_bytes());
    h.update(&replicate.to_le_bytes());
    let d = h.finalize();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d.as_bytes()[..8]);
    u64::from_le_bytes(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn job_key_round_trips_as_hex() {
        let k = JobKey(0x0123_4567_89ab_cdef_0011_2233_4455_6677);
        let s = k.to_string();
        assert_eq!(s, "0123456789abcdef0011223344556677");
        assert_eq!(s.parse::<JobKey>().unwrap(), k);
        assert!("xyz".parse::<JobKey>().is_err());
        assert_eq!(JobKey::from_bytes(k.to_bytes()), k);
    }

    #[test]
    fn negative_zero_hashes_as_zero() {
        let mut a = Canon::new();
        a.f64(-0.0);
        let mut b = Canon::new();
        b.f64(0.0);
        assert_eq!(a.bytes(), b.bytes());
    }

    #[test]
    fn canonical_top_level_keys_are_sorted() {
        let names = [
            "gains",
            "law",
            "perturbation",
            "plant",
            "reference",
            "replicate",
            "run",
            "sampling",
            "semantics",
        ];
        let mut sorted = names;
        sorted.sort_unstable();
        assert_eq!(names, sorted);
    }
}
