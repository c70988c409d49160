//! The FFT kernel: causal convolutions with the Markov sequences by real FFT.
//!
//! G, T = (I + G K2)^-1 G and S = (I + G K2)^-1 are block lower-triangular Toeplitz, so
//! `G u`, `T w` and `S r` are causal convolutions of length N with the Markov blocks
//! h_j, t_j, s_j. Zero-padded to a power of two L >= 2N - 1, a linear convolution is a product
//! of spectra; the closed-loop solve is therefore exact (T and S are formed once per operator
//! by block forward substitution, [`Operator::t_blocks`]), not an iteration. O(N log N) per job
//! and channel, O(N) memory: for long horizons when only Markov parameters are known. Each
//! column is transformed on its own, so a job's numbers do not depend on its batch.
//!
//! An FFT's rounding error is uniform over the output (about eps log L max|h| max|x|), so a
//! Markov sequence that grows along the horizon (an unstable plant or closed loop) would swamp
//! the early samples. The kernel therefore convolves exponentially weighted sequences,
//! h_j rho^-j and x_i rho^-i, and rescales the output by rho^i (exact in exact arithmetic);
//! rho >= 1 is the growth rate of the sequences between the two halves of the horizon (capped
//! so that rho^N <= 1e200: a trial growing faster than that diverges anyway).

use super::TrialKernel;
use crate::operator::Operator;
use faer::{MatMut, MatRef, Par};
use realfft::num_complex::Complex;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use std::sync::Arc;

pub(super) const NAME: &str = "fft";

/// Spectra of one operator's Markov sequences and the FFT workspaces.
pub struct FftConvolution {
    n: usize,
    m: usize,
    r: usize,
    len: usize,
    forward: Arc<dyn RealToComplex<f64>>,
    inverse: Arc<dyn ComplexToReal<f64>>,
    /// Spectra of the m x r blocks of G, block (a, k) at index a r + k (built on first use).
    g: Vec<Vec<Complex<f64>>>,
    /// Spectra of T's blocks (m x r).
    t: Vec<Vec<Complex<f64>>>,
    /// Spectra of S's blocks (m x m).
    s: Vec<Vec<Complex<f64>>>,
    /// rho^-i and rho^i, i < N (all ones for sequences that do not grow).
    down: Vec<f64>,
    up: Vec<f64>,
    buf: Vec<f64>,
    spec: Vec<Complex<f64>>,
    acc: Vec<Vec<Complex<f64>>>,
    scratch_fwd: Vec<Complex<f64>>,
    scratch_inv: Vec<Complex<f64>>,
}

impl std::fmt::Debug for FftConvolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FftConvolution")
            .field("n", &self.n)
            .field("len", &self.len)
            .finish_non_exhaustive()
    }
}

/// Which operator a term convolves with.
#[derive(Clone, Copy)]
enum Which {
    G,
    T,
    S,
}

impl FftConvolution {
    /// A kernel for `op`. Builds nothing N x N; the spectra are formed on first use.
    pub fn new(op: &Operator) -> Self {
        let (n, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
        let len = (2 * n).next_power_of_two().max(2);
        let mut planner = RealFftPlanner::<f64>::new();
        let forward = planner.plan_fft_forward(len);
        let inverse = planner.plan_fft_inverse(len);
        let half = len / 2 + 1;
        let rho = growth_rate(op);
        let down: Vec<f64> = (0..n).map(|i| rho.powi(-(i as i32))).collect();
        let up: Vec<f64> = (0..n).map(|i| rho.powi(i as i32)).collect();
        Self {
            down,
            up,
            n,
            m,
            r,
            len,
            scratch_fwd: forward.make_scratch_vec(),
            scratch_inv: inverse.make_scratch_vec(),
            forward,
            inverse,
            g: Vec::new(),
            t: Vec::new(),
            s: Vec::new(),
            buf: vec![0.0; len],
            spec: vec![Complex::new(0.0, 0.0); half],
            acc: vec![vec![Complex::new(0.0, 0.0); half]; m],
        }
    }

    /// Spectra of the blocks of a stacked Markov sequence ((N m) x cols).
    fn spectra(&mut self, blocks: MatRef<'_, f64>, cols: usize) -> Vec<Vec<Complex<f64>>> {
        let (n, m) = (self.n, self.m);
        let mut out = Vec::with_capacity(m * cols);
        for a in 0..m {
            for k in 0..cols {
                self.buf.fill(0.0);
                for j in 0..n {
                    self.buf[j] = blocks[(j * m + a, k)] * self.down[j];
                }
                let mut s = vec![Complex::new(0.0, 0.0); self.len / 2 + 1];
                self.forward
                    .process_with_scratch(&mut self.buf, &mut s, &mut self.scratch_fwd)
                    .expect("buffer lengths come from the plan");
                out.push(s);
            }
        }
        out
    }

    fn ensure(&mut self, op: &Operator, which: Which) {
        match which {
            Which::G if self.g.is_empty() => self.g = self.spectra(op.markov(), self.r),
            Which::T if self.t.is_empty() => self.t = self.spectra(op.t_blocks(), self.r),
            Which::S if self.s.is_empty() => self.s = self.spectra(op.s_blocks(), self.m),
            _ => {}
        }
    }

    /// For every column: `out = base + sum over terms of sign * (H x)`, each term
    /// (operator, input with `ch` channels per sample, sign).
    fn apply(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        base: Option<MatRef<'_, f64>>,
        mut out: MatMut<'_, f64>,
    ) {
        let (n, m, len) = (self.n, self.m, self.len);
        let scale = 1.0 / len as f64;
        for c in 0..out.ncols() {
            for acc in self.acc.iter_mut() {
                acc.fill(Complex::new(0.0, 0.0));
            }
            for &(which, x, ch, sign) in terms {
                let spectra = match which {
                    Which::G => &self.g,
                    Which::T => &self.t,
                    Which::S => &self.s,
                };
                for k in 0..ch {
                    self.buf.fill(0.0);
                    for i in 0..n {
                        self.buf[i] = x[(i * ch + k, c)] * self.down[i];
                    }
                    self.forward
                        .process_with_scratch(&mut self.buf, &mut self.spec, &mut self.scratch_fwd)
                        .expect("buffer lengths come from the plan");
                    for (a, acc) in self.acc.iter_mut().enumerate() {
                        let h = &spectra[a * ch + k];
                        for ((z, hz), xz) in acc.iter_mut().zip(h).zip(&self.spec) {
                            *z += hz * xz * sign;
                        }
                    }
                }
            }
            for a in 0..m {
                let acc = &mut self.acc[a];
                // A real signal's spectrum has real DC and Nyquist bins; drop the rounding.
                acc[0].im = 0.0;
                let last = acc.len() - 1;
                acc[last].im = 0.0;
                self.inverse
                    .process_with_scratch(acc, &mut self.buf, &mut self.scratch_inv)
                    .expect("buffer lengths come from the plan");
                for i in 0..n {
                    let row = i * m + a;
                    let v = self.buf[i] * scale * self.up[i];
                    out[(row, c)] = match base {
                        Some(b) => b[(row, c)] + v,
                        None => v,
                    };
                }
            }
        }
    }
}

/// The weighting rate rho of the module docs: the largest over the Markov sequences of G, T
/// and S of (max |h_j| over the second half / max over the first half)^(1 / half), at least 1
/// (so bounded or decaying sequences, transient bumps included, are not weighted).
fn growth_rate(op: &Operator) -> f64 {
    let (n, m) = (op.n_samples(), op.n_outputs());
    let half = n / 2;
    if half == 0 {
        return 1.0;
    }
    let mut rho = 1.0_f64;
    for seq in [op.markov(), op.t_blocks(), op.s_blocks()] {
        let range_max = |lo: usize, hi: usize| {
            let mut v = 0.0_f64;
            for row in lo * m..hi * m {
                for k in 0..seq.ncols() {
                    v = v.max(seq[(row, k)].abs());
                }
            }
            v
        };
        let (head, tail) = (range_max(0, half), range_max(half, n));
        if head > 0.0 && head.is_finite() && tail > head {
            rho = rho.max((tail / head).powf(1.0 / half as f64));
        }
    }
    let cap = 10f64.powf(200.0 / n as f64);
    if rho.is_finite() {
        rho.min(cap)
    } else {
        cap
    }
}

impl TrialKernel for FftConvolution {
    fn name(&self) -> &'static str {
        NAME
    }

    fn open_loop(
        &mut self,
        op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.ensure(op, Which::G);
        let ch = self.r;
        self.apply(&[(Which::G, u, ch, -1.0)], Some(r), e);
    }

    fn apply_s(&mut self, op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, _par: Par) {
        self.ensure(op, Which::S);
        let ch = self.m;
        self.apply(&[(Which::S, r, ch, 1.0)], None, out);
    }

    fn closed_loop(
        &mut self,
        op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.ensure(op, Which::T);
        let ch = self.r;
        self.apply(&[(Which::T, w, ch, -1.0)], Some(sr), e);
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.ensure(op, Which::T);
        self.ensure(op, Which::S);
        let nr = op.n_samples() * op.n_inputs();
        let (w, r) = wr.split_at_row(nr);
        let (cr, cm) = (self.r, self.m);
        self.apply(&[(Which::T, w, cr, -1.0), (Which::S, r, cm, 1.0)], None, e);
    }
}
