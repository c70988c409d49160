//! The FFT kernel: causal convolutions with the Markov sequences, the leading lags summed
//! directly and the rest by blocks, by real FFT.
//!
//! G, T = (I + G K2)^-1 G and S = (I + G K2)^-1 are block lower-triangular Toeplitz, so
//! `G u`, `T w` and `S r` are causal convolutions y_i = sum_{j <= i} h_j x_{i-j} (i < N) with
//! the Markov blocks h_j, t_j, s_j (one scalar convolution per channel pair). The closed-loop
//! solve is therefore exact (T and S are formed once per operator by block forward
//! substitution, [`Operator::t_blocks`]), not an iteration. O(N) memory and nothing N x N: for
//! long horizons when only Markov parameters are known. Every column is computed on its own with
//! the operator's partition, so a job's numbers do not depend on its batch.
//!
//! # Partition
//!
//! The lags are split at a head length H: y = sum_{j < H} h_j x_{i-j} (summed directly, H N
//! products) + the tail, the convolution of h'_l = h_{H+l} with x, shifted by H. The tail is cut
//! into K = ceil((N - H) / B) blocks of B lags (B a power of two): h'^p holds the lags
//! [pB, pB + B), x^q the samples [qB, qB + B), and h' * x = sum_{p+q<K} h'^p * x^q. Block spectra
//! of length 2B are formed once per operator (h') and once per column (x); output block s
//! (samples [sB, sB + 2B - 1), overlap-added) is one inverse transform of sum_{p+q=s} H^p X^q.
//! Cost per channel pair: ~ 2 H N (direct) + 20 K B log2(2B) (transforms) + 4 K^2 B (spectral
//! products) flops; H = 0, B = N (K = 1) is the plain zero-padded FFT.
//!
//! # Error bound, and the choice of H and B
//!
//! A transform of length L has a normwise error (about c eps log2 L relative, in the 2-norm), so
//! one zero-padded FFT over the whole horizon computes every y_i with an absolute error of about
//! eps log2 L ||h||_2 ||x||_2: uniform over the output. Where a Markov sequence grows or decays
//! by orders of magnitude along the horizon (unstable plants or loops, fast decay) samples far
//! below the largest lose their digits, and the iteration carries the loss over the trials
//! (random cases reached 1.8e-9 relative with decaying and 2.8e2 with growing sequences, against
//! the dense kernel). By blocks the error is instead, for output i in output blocks s - 1 and s,
//!
//!   |err_i| <= c eps log2(2B) sum over pairs (p, q) with p + q in {s - 1, s} of
//!              ||h'^p||_2 ||x^q||_2  <=  c eps B log2(2B) sum_{p, q} max|h'^p| max|x^q|.
//!
//! Every such pair (p, q) contains a lag pair (j, i - H - j) with j in block p and i - H - j in
//! block q, distinct pairs distinct ones. So if H'_j >= |h'_j| is an envelope that varies by at
//! most a factor D inside every block, and X likewise with a factor D_x,
//!
//!   |err_i| <= c eps B log2(2B) D D_x (H' * X)_{i - H}   (the direct head: eps H (|h| * |x|)_i),
//!
//! the direct summation bound eps N (|h| * |x|)_i of the dense kernel with |h|, |x| replaced by
//! their envelopes and N by B log2(2B) D D_x (a worst case; rounding errors add up like a random
//! walk, ~ sqrt(B) less). The envelope of a Markov sequence's tail is H'_j =
//! max(min(max_{H <= j' <= j} |h_j'|, max_{j' >= j} |h_j'|), f max_j |h_j|): running maxima from
//! both sides, so oscillation and zero crossings do not count as variation, growth and decay do,
//! floored at f = [`ENVELOPE_FLOOR`] of the sequence's peak.
//!
//! For every H in 0, 1, 2, 4, ..., N, B(H) is the largest power of two (at most N - H rounded
//! up) for which the tail envelopes of all Markov sequences of G, T and S (each channel pair)
//! vary by at most D = [`BLOCK_RANGE`] inside every block; the (H, B(H)) of least estimated cost
//! is the operator's partition ([`FftConvolution::partition_for`]). A fast initial decay goes
//! to the head (a short H, long blocks after it); a sequence that grows along the whole horizon
//! by a factor Gamma needs K ~ log(Gamma) / log(D) blocks, at most a few hundred within f64's
//! range. Bounded and slowly varying sequences keep (nearly) the plain FFT (H <= 1, K = 1).
//!
//! The inputs change per trial, so D_x is bounded per column: the column's tail block length is
//! the longest power of two at most B for which the envelope X of every input channel (samples
//! below N - H) varies by at most D_x = [`INPUT_RANGE`] inside every block. X is formed like H':
//! X_t = max(min(max_{t' <= t} |x_t'|, max_{t' >= t} |x_t'|), f max_t |x_t|), so oscillation,
//! zero crossings and interior zero runs do not count, growth and decay do, and it is held
//! constant before the first and after the last sample above the floor (an input that starts
//! from exact zeros or ends in them keeps long blocks). Every block is checked, the first one
//! included: an input that grows by orders of magnitude inside the first block (a trial input
//! of a diverging iteration, small at the start of the horizon and large at its end) would
//! otherwise put the uniform error of a long transform, eps ||h|| ||x||, on the small early
//! outputs, and a diverging iteration amplifies those errors from trial to trial faster than
//! the signal itself grows. (An earlier rule compared only the maxima of neighbouring
//! half-blocks, which leaves the first half-block unbounded: the random case seed =
//! 8086356526718208024 of the property test, lead 2 P-type, K2 = 0, N = 37, the input growing
//! from 0.4 to 1e4 over the 35 tail samples by trial 5, ran H = 2 as one block of 64 and
//! reached 1.7e-9 against the dense kernel by trial 16; now 6.7e-15.) Since a signal that starts
//! near zero (a sine, a ramp) or crosses zero early while it grows would otherwise get short
//! blocks from its first samples, the samples t < T0 may be convolved with the tail lags
//! directly (T0 N products) and the rule applied to the rest (samples below T0 taken as zero):
//! of T0 = 0, 8, 16, 32, ..., at most half the tail, with a block of at least [`DIRECT_BELOW`],
//! the one of least estimated cost (direct products, transforms, spectral products); a column
//! for which none is admissible is summed directly (N^2 / 2 products).
//!
//! The end of an input has the same trouble in mirror image: a learning input that crosses zero
//! (or decays) in its last samples has a right-hand running maximum that drops there, by orders
//! of magnitude within the last block (a 20,000-sample column reached 580x), which left it no
//! admissible block. So where the blocks are still short, the samples t >= E of an end cut may
//! be convolved with the tail lags directly ((N - H - E)^2 / 2 products) and the rule applied to
//! the rest (samples from E on taken as zero). The cut is placed just after the largest sample of
//! the last 16, 64, 256 or 1024 tail samples ([`END_CUTS`]) of one input channel, so that
//! channel's cut signal ends on a sample that no later one exceeds. Every input channel proposes
//! its cuts: with several inputs, the one that drops at the end need not be the first. The error
//! bound holds as for T0: the blocks see a signal whose envelope is checked (every channel's),
//! and the rest is summed directly. The cut that admits the longest blocks
//! with the last start tried is kept if, with its own best start, it lowers the estimated cost.
//! The choice depends on the column alone, so batch independence holds.
//!
//! The tests check the result, not only the model: the property test and the fixed seeds of
//! `tests/kernels.rs` compare with the dense kernel on every trial (1e-9 relative) with the
//! chosen partition and, by transforms, with every head and its admissible blocks; long
//! horizons (N = 4000 and 20,000, decaying and growing) are compared with the state-space
//! kernel.

use super::TrialKernel;
use crate::dot::dot;
use crate::operator::Operator;
use faer::{MatMut, MatRef, Par};
use realfft::num_complex::Complex;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use std::sync::Arc;

pub(super) const NAME: &str = "fft";

/// D of the module docs: the largest variation of a Markov sequence's envelope inside a block.
pub const BLOCK_RANGE: f64 = 16.0;
/// D_x of the module docs: the largest variation of an input's envelope inside a tail block.
pub const INPUT_RANGE: f64 = 16.0;
/// f of the module docs: the envelope's floor relative to the sequence's largest |h_j|.
pub const ENVELOPE_FLOOR: f64 = 1e-24;

/// Block lengths below this are summed directly (no transforms).
pub const DIRECT_BELOW: usize = 16;

/// Transforms of length 2B and their scratch space.
struct Plan {
    forward: Arc<dyn RealToComplex<f64>>,
    inverse: Arc<dyn ComplexToReal<f64>>,
    scratch_fwd: Vec<Complex<f64>>,
    scratch_inv: Vec<Complex<f64>>,
}

/// The lags (summed directly) and tail block spectra of one operator's Markov blocks, and the
/// workspaces.
pub struct FftConvolution {
    n: usize,
    m: usize,
    r: usize,
    /// H and the longest B of the module docs.
    head: usize,
    block: usize,
    /// Plans for B = 2^level, built on first use.
    plans: Vec<Option<Plan>>,
    /// Per operator (G, T, S) and channel pair (a, k) at index a cols + k: the N lags. Built on
    /// first use.
    lags: [Vec<Vec<f64>>; 3],
    /// Per operator, level (B = 2^level) and channel pair: the tail block spectra of length
    /// B + 1 (block p at p (B + 1)). Built on first use.
    tails: [Vec<Vec<Vec<Complex<f64>>>>; 3],
    /// Tail block spectra of one column's input channels (r + m slots of K (B + 1) <= 2 N + 2).
    xs: Vec<Vec<Complex<f64>>>,
    buf: Vec<f64>,
    acc: Vec<Complex<f64>>,
    /// One input channel of a column and one output channel's direct sums.
    xcol: Vec<f64>,
    ycol: Vec<f64>,
    /// Per input channel of the column being computed (r + m slots of N - H): |x_t| (non-finite
    /// as the largest f64) and its suffix maxima max_{t' >= t} |x_t'|, formed once per column
    /// for every start T0 the column's partition tries.
    in_mag: Vec<Vec<f64>>,
    in_suffix: Vec<Vec<f64>>,
    /// Scratch of [`largest_within`]: the chunk minima and maxima of one level.
    chunk_lo: Vec<f64>,
    chunk_hi: Vec<f64>,
    /// Columns whose block length falls below this are summed directly.
    direct_below: usize,
    /// Columns summed directly and by transforms so far.
    columns: [usize; 2],
    /// Columns whose last input samples were convolved directly (an end cut) so far.
    end_cuts: usize,
}

impl std::fmt::Debug for FftConvolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FftConvolution")
            .field("n", &self.n)
            .field("head", &self.head)
            .field("block", &self.block)
            .finish_non_exhaustive()
    }
}

/// Which operator a term convolves with.
#[derive(Clone, Copy)]
enum Which {
    G = 0,
    T = 1,
    S = 2,
}

/// The block lengths 2^level, level < LEVELS.
const LEVELS: usize = usize::BITS as usize;

impl FftConvolution {
    /// A kernel for `op` with the partition of the module docs ([`Self::partition_for`]).
    /// Builds nothing N x N; the spectra are formed on first use.
    pub fn new(op: &Operator) -> Self {
        let (head, block) = Self::partition_for(op);
        Self {
            direct_below: DIRECT_BELOW,
            ..Self::with_partition(op, head, block)
        }
    }

    /// A kernel with a given head length H (at most N) and longest tail block length B
    /// (rounded up to a power of two, at most N - H rounded up; per column the inputs' envelopes
    /// may shorten it), the tail always by transforms (also for blocks below [`DIRECT_BELOW`]).
    /// For tests and benchmarks: the error bound of the module docs holds for
    /// any B up to the one the envelopes allow after that head; longer blocks bring back the
    /// plain FFT's uniform rounding.
    pub fn with_partition(op: &Operator, head: usize, block: usize) -> Self {
        let (n, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
        let head = head.min(n);
        let rest = n - head;
        let block = block
            .max(1)
            .next_power_of_two()
            .min(rest.max(1).next_power_of_two());
        Self {
            n,
            m,
            r,
            head,
            block,
            plans: (0..LEVELS).map(|_| None).collect(),
            lags: Default::default(),
            tails: Default::default(),
            xs: vec![vec![Complex::new(0.0, 0.0); 2 * rest + 2]; r + m],
            buf: vec![0.0; 2 * block],
            acc: vec![Complex::new(0.0, 0.0); block + 1],
            xcol: vec![0.0; n],
            ycol: vec![0.0; n],
            in_mag: vec![vec![0.0; rest]; r + m],
            in_suffix: vec![vec![0.0; rest]; r + m],
            chunk_lo: Vec::with_capacity(rest.div_ceil(2)),
            chunk_hi: Vec::with_capacity(rest.div_ceil(2)),
            direct_below: 1,
            columns: [0; 2],
            end_cuts: 0,
        }
    }

    /// (H, B) of the module docs for `op`: for each head length H in 0, 1, 2, 4, ..., N the
    /// longest admissible tail block B(H), and of those the pair of least estimated cost.
    pub fn partition_for(op: &Operator) -> (usize, usize) {
        partition(op)
    }

    /// B(H) of the module docs: the longest tail block length the envelopes of `op`'s Markov
    /// sequences admit after a head of `head` lags.
    pub fn tail_block_for(op: &Operator, head: usize) -> usize {
        tail_block(&magnitudes(op), op.n_samples(), head)
    }

    /// How many columns this kernel has computed by direct sums only and with tail transforms.
    pub fn columns_run(&self) -> (usize, usize) {
        (self.columns[0], self.columns[1])
    }

    /// How many of the columns computed with tail transforms had their last input samples
    /// convolved directly (an end cut) so far.
    pub fn end_cuts_run(&self) -> usize {
        self.end_cuts
    }

    /// The kernel's head length H and longest tail block length B.
    pub fn partition(&self) -> (usize, usize) {
        (self.head, self.block)
    }

    fn ensure(&mut self, op: &Operator, which: Which) {
        let w = which as usize;
        if !self.lags[w].is_empty() {
            return;
        }
        let (seq, cols) = match which {
            Which::G => (op.markov(), self.r),
            Which::T => (op.t_blocks(), self.r),
            Which::S => (op.s_blocks(), self.m),
        };
        let (n, m) = (self.n, self.m);
        for a in 0..m {
            for k in 0..cols {
                self.lags[w].push((0..n).map(|j| seq[(j * m + a, k)]).collect());
            }
        }
        self.tails[w] = (0..LEVELS).map(|_| Vec::new()).collect();
    }

    /// The plan and the operator's tail spectra for B = 2^level.
    fn ensure_level(&mut self, which: Which, level: usize) {
        let b = 1usize << level;
        if self.plans[level].is_none() {
            let mut planner = RealFftPlanner::<f64>::new();
            let forward = planner.plan_fft_forward(2 * b);
            let inverse = planner.plan_fft_inverse(2 * b);
            self.plans[level] = Some(Plan {
                scratch_fwd: forward.make_scratch_vec(),
                scratch_inv: inverse.make_scratch_vec(),
                forward,
                inverse,
            });
        }
        let w = which as usize;
        if !self.tails[w][level].is_empty() {
            return;
        }
        let (head, rest) = (self.head, self.n - self.head);
        let blocks = rest.div_ceil(b);
        let mut tails = Vec::with_capacity(self.lags[w].len());
        for h in &self.lags[w] {
            let mut s = vec![Complex::new(0.0, 0.0); blocks * (b + 1)];
            let plan = self.plans[level].as_mut().expect("planned above");
            block_spectra(plan, &mut self.buf, b, rest, |l| h[head + l], &mut s);
            tails.push(s);
        }
        self.tails[w][level] = tails;
    }

    /// For every column: `out = base + sum over terms of sign * (H x)`, each term
    /// (operator, input with `ch` channels per sample, sign).
    fn apply(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        base: Option<MatRef<'_, f64>>,
        mut out: MatMut<'_, f64>,
    ) {
        let (n, m) = (self.n, self.m);
        let rest = n - self.head;
        for c in 0..out.ncols() {
            for i in 0..n * m {
                out[(i, c)] = match base {
                    Some(b) => b[(i, c)],
                    None => 0.0,
                };
            }
            // The column's block length: also the inputs' envelopes (samples i < N - H) vary by
            // at most INPUT_RANGE inside a block ([`Self::input_block`]). The input samples t < T0
            // (T0 = 0, 8, 16, ... at most half the tail) may be convolved with the tail lags
            // directly instead, which leaves the envelope of the rest to bound the blocks: of
            // the T0 with an admissible block, the one of least estimated cost ([`column_cost`]).
            // Likewise the samples from an end cut E on ([`END_CUTS`]): where the blocks are
            // still short (an input that decays or crosses zero just before the horizon ends),
            // cuts at the largest sample of each of the last few stretches are tried.
            let (mut start, mut end, mut block) = (0, rest, 0);
            if rest > 0 {
                self.input_magnitudes(terms, c);
                let (chosen, last_start) = self.best_start(terms, rest);
                let mut best = f64::INFINITY;
                if let Some((s, b, cost)) = chosen {
                    (start, block, best) = (s, b, cost);
                }
                if block < self.block {
                    // The cut that admits the longest blocks with the start constraint mostly
                    // lifted (the last start tried), then the starts again with that cut.
                    // Each input channel proposes its own cuts: the one whose end drops is
                    // not necessarily the first.
                    let mut cut = (rest, block);
                    let channels: usize = terms.iter().map(|t| t.2).sum();
                    for len in END_CUTS {
                        if 4 * len > rest {
                            break;
                        }
                        for slot in 0..channels {
                            let e = self.end_cut(slot, len);
                            if e > last_start && e < rest && e != cut.0 {
                                let b = self.input_block(terms, last_start, e);
                                if b > cut.1 {
                                    cut = (e, b);
                                }
                            }
                        }
                    }
                    if cut.0 < rest {
                        if let (Some((s, b, cost)), _) = self.best_start(terms, cut.0) {
                            if cost < best {
                                (start, end, block) = (s, cut.0, b);
                            }
                        }
                    }
                }
            }
            if rest == 0 || block < self.direct_below {
                self.columns[0] += 1;
                self.apply_direct(terms, n, c, out.as_mut());
            } else {
                self.columns[1] += 1;
                if self.head > 0 {
                    self.apply_direct(terms, self.head, c, out.as_mut());
                }
                if start > 0 {
                    self.apply_range(terms, 0..start, c, out.as_mut());
                }
                if end < rest {
                    self.end_cuts += 1;
                    self.apply_range(terms, end..rest, c, out.as_mut());
                }
                let level = block.trailing_zeros() as usize;
                self.apply_tail(terms, level, start..end, c, out.as_mut());
            }
        }
    }

    /// The start T0 = 0, 8, 16, ... (at most half the tail) of least estimated cost whose block
    /// ([`Self::input_block`], samples from `end` on zeroed) is admissible, as (start, block,
    /// cost) if there is one, and the last start tried.
    fn best_start(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        end: usize,
    ) -> (Option<(usize, usize, f64)>, usize) {
        let rest = self.n - self.head;
        let mut best: Option<(usize, usize, f64)> = None;
        let mut t0 = 0;
        loop {
            let b = self.input_block(terms, t0, end);
            if b >= self.direct_below {
                let cost = column_cost(self.n, self.head, t0, end, b);
                if best.is_none_or(|(_, _, c)| cost < c) {
                    best = Some((t0, b, cost));
                }
                if b == self.block {
                    // Longer starts only add direct products.
                    return (best, t0);
                }
            }
            if 2 * t0.max(4) > rest.min(end) {
                return (best, t0);
            }
            t0 = (2 * t0).max(8);
        }
    }

    /// |x_t| (non-finite as the largest f64) of every input channel of column `c` (samples
    /// t < N - H) into `in_mag`, and their suffix maxima into `in_suffix`.
    fn input_magnitudes(&mut self, terms: &[(Which, MatRef<'_, f64>, usize, f64)], c: usize) {
        let rest = self.n - self.head;
        let mut slot = 0;
        for &(_, x, ch, _) in terms {
            for k in 0..ch {
                let mag = &mut self.in_mag[slot][..rest];
                for (i, v) in mag.iter_mut().enumerate() {
                    let a = x[(i * ch + k, c)].abs();
                    *v = if a.is_finite() { a } else { f64::MAX };
                }
                suffix_maxima(mag, &mut self.in_suffix[slot][..rest]);
                slot += 1;
            }
        }
    }

    /// The longest power of two at most B for which the envelope of every input channel of the
    /// column ([`Self::input_magnitudes`]), samples below `start` and from `end` on zeroed,
    /// varies by at most [`INPUT_RANGE`] inside every block of its samples i < N - H
    /// ([`input_envelope`]).
    fn input_block(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        start: usize,
        end: usize,
    ) -> usize {
        let rest = self.n - self.head;
        let channels: usize = terms.iter().map(|t| t.2).sum();
        let mut block = self.block;
        for slot in 0..channels {
            let env = &mut self.ycol[..rest];
            let mag = &self.in_mag[slot][..rest];
            if end >= rest {
                input_envelope(mag, &self.in_suffix[slot][..rest], start, env);
            } else {
                // The suffix maxima of the cut signal, then its envelope, held after the cut.
                let suffix = &mut self.xcol[..end];
                suffix_maxima(&mag[..end], suffix);
                input_envelope(&mag[..end], suffix, start, &mut env[..end]);
                let held = env[end - 1];
                env[end..].fill(held);
            }
            let b = largest_within(
                env,
                block,
                INPUT_RANGE,
                &mut self.chunk_lo,
                &mut self.chunk_hi,
            );
            block = block.min(b);
        }
        block
    }

    /// The end cut for a last stretch of `len` tail samples: one past the largest sample of the
    /// column's input channel `slot` ([`Self::input_magnitudes`]) among the last `len` (the
    /// last such sample), so that this channel's cut signal ends on a sample no later one
    /// exceeds.
    fn end_cut(&self, slot: usize, len: usize) -> usize {
        let rest = self.n - self.head;
        let mag = &self.in_mag[slot][rest - len..rest];
        let mut at = len - 1;
        for (t, &v) in mag.iter().enumerate().rev() {
            if v > mag[at] {
                at = t;
            }
        }
        rest - len + at + 1
    }

    /// The tail lags (j >= H) against the input samples t in `samples` (below T0, or from an end
    /// cut on), summed directly: y_i += sum_{t in samples, i - t >= H} h_{i - t} x_t.
    fn apply_range(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        samples: std::ops::Range<usize>,
        c: usize,
        mut out: MatMut<'_, f64>,
    ) {
        let (n, m, head) = (self.n, self.m, self.head);
        for a in 0..m {
            self.ycol.fill(0.0);
            for &(which, x, ch, sign) in terms {
                for k in 0..ch {
                    let h = &self.lags[which as usize][a * ch + k];
                    for t in samples.start..samples.end.min(n - head) {
                        let xt = sign * x[(t * ch + k, c)];
                        if xt == 0.0 {
                            continue;
                        }
                        for (y, hj) in self.ycol[t + head..].iter_mut().zip(&h[head..]) {
                            *y += hj * xt;
                        }
                    }
                }
            }
            for i in 0..n {
                out[(i * m + a, c)] += self.ycol[i];
            }
        }
    }

    /// Direct sums over the first `lags` lags, sum_{j < min(lags, i + 1)} h_j x_{i - j}, added
    /// to column `c` (fixed-order dot products, [`dot`]).
    fn apply_direct(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        lags: usize,
        c: usize,
        mut out: MatMut<'_, f64>,
    ) {
        let (n, m) = (self.n, self.m);
        for a in 0..m {
            self.ycol.fill(0.0);
            for &(which, x, ch, sign) in terms {
                for k in 0..ch {
                    // The input in reverse (xcol[n - 1 - t] = x_t), so that x_{i-j} runs forward
                    // with j: y_i = dot(h_0..h_{len-1}, x_i..x_{i-len+1}).
                    for (t, v) in self.xcol.iter_mut().rev().enumerate() {
                        *v = x[(t * ch + k, c)];
                    }
                    let h = &self.lags[which as usize][a * ch + k];
                    for (i, y) in self.ycol.iter_mut().enumerate() {
                        let len = lags.min(i + 1);
                        let from = n - 1 - i;
                        *y += sign * dot(&h[..len], &self.xcol[from..from + len]);
                    }
                }
            }
            for i in 0..n {
                out[(i * m + a, c)] += self.ycol[i];
            }
        }
    }

    /// The tail's partitioned convolution of the module docs with B = 2^level (input samples
    /// outside `samples` left out: [`Self::apply_range`]), added to column `c` of `out`.
    fn apply_tail(
        &mut self,
        terms: &[(Which, MatRef<'_, f64>, usize, f64)],
        level: usize,
        samples: std::ops::Range<usize>,
        c: usize,
        mut out: MatMut<'_, f64>,
    ) {
        for &(which, _, _, _) in terms {
            self.ensure_level(which, level);
        }
        let (m, head) = (self.m, self.head);
        let rest = self.n - head;
        let b = 1usize << level;
        let nb = rest.div_ceil(b);
        let half = b + 1;
        let scale = 1.0 / (2 * b) as f64;
        let plan = self.plans[level].as_mut().expect("planned in ensure_level");
        let buf = &mut self.buf[..2 * b];
        let acc = &mut self.acc[..half];
        // Block spectra of every input channel of every term (samples i < N - H).
        let mut slot = 0;
        for &(_, x, ch, _) in terms {
            for k in 0..ch {
                let xs = &mut self.xs[slot][..nb * half];
                let xi = |i: usize| {
                    if samples.contains(&i) {
                        x[(i * ch + k, c)]
                    } else {
                        0.0
                    }
                };
                block_spectra(plan, buf, b, rest, xi, xs);
                slot += 1;
            }
        }
        for a in 0..m {
            for s in 0..nb {
                acc.fill(Complex::new(0.0, 0.0));
                let mut slot = 0;
                for &(which, _, ch, sign) in terms {
                    let spectra = &self.tails[which as usize][level];
                    for k in 0..ch {
                        let h = &spectra[a * ch + k];
                        let xs = &self.xs[slot];
                        for p in 0..=s {
                            let q = s - p;
                            let hp = &h[p * half..(p + 1) * half];
                            let xq = &xs[q * half..(q + 1) * half];
                            spectral_product(acc, hp, xq, sign);
                        }
                        slot += 1;
                    }
                }
                // A real signal's spectrum has real DC and Nyquist bins; drop the rounding.
                acc[0].im = 0.0;
                acc[b].im = 0.0;
                plan.inverse
                    .process_with_scratch(acc, buf, &mut plan.scratch_inv)
                    .expect("buffer lengths come from the plan");
                for (t, v) in buf.iter().enumerate() {
                    let i = s * b + t;
                    if i >= rest {
                        break;
                    }
                    out[((i + head) * m + a, c)] += v * scale;
                }
            }
        }
    }
}

/// `acc += h x sign` element by element (complex products, as `num_complex` forms them: every
/// product and sum rounded on its own), compiled for AVX2 where the CPU has it: the same bits
/// on every path.
fn spectral_product(acc: &mut [Complex<f64>], h: &[Complex<f64>], x: &[Complex<f64>], sign: f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { spectral_product_avx2(acc, h, x, sign) };
        }
    }
    spectral_product_portable(acc, h, x, sign)
}

/// [`spectral_product_portable`] compiled with AVX2.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn spectral_product_avx2(
    acc: &mut [Complex<f64>],
    h: &[Complex<f64>],
    x: &[Complex<f64>],
    sign: f64,
) {
    spectral_product_portable(acc, h, x, sign)
}

/// The one definition of [`spectral_product`]'s arithmetic.
#[inline(always)]
fn spectral_product_portable(
    acc: &mut [Complex<f64>],
    h: &[Complex<f64>],
    x: &[Complex<f64>],
    sign: f64,
) {
    for ((z, hz), xz) in acc.iter_mut().zip(h).zip(x) {
        let re = (hz.re * xz.re - hz.im * xz.im) * sign;
        let im = (hz.re * xz.im + hz.im * xz.re) * sign;
        z.re += re;
        z.im += im;
    }
}

/// Block spectra (length 2B transforms of B samples, zero-padded) of `seq(l)`, l < `len`.
fn block_spectra(
    plan: &mut Plan,
    buf: &mut [f64],
    b: usize,
    len: usize,
    seq: impl Fn(usize) -> f64,
    out: &mut [Complex<f64>],
) {
    let buf = &mut buf[..2 * b];
    let half = b + 1;
    for p in 0..len.div_ceil(b) {
        buf.fill(0.0);
        for (t, v) in buf[..b].iter_mut().enumerate() {
            let l = p * b + t;
            if l < len {
                *v = seq(l);
            }
        }
        plan.forward
            .process_with_scratch(
                buf,
                &mut out[p * half..(p + 1) * half],
                &mut plan.scratch_fwd,
            )
            .expect("buffer lengths come from the plan");
    }
}

/// [`FftConvolution::partition_for`].
fn partition(op: &Operator) -> (usize, usize) {
    let n = op.n_samples();
    let mags = magnitudes(op);
    let mut best = (n, 1, cost(n, n, 1));
    let mut head = 0;
    while head < n {
        let block = tail_block(&mags, n, head);
        let c = cost(n, head, block);
        if c < best.2 {
            best = (head, block, c);
        }
        head = if head == 0 { 1 } else { 2 * head };
    }
    (best.0, best.1)
}

/// |h_j| of every channel pair of G, T and S (non-finite values count as the largest).
fn magnitudes(op: &Operator) -> Vec<Vec<f64>> {
    let (n, m) = (op.n_samples(), op.n_outputs());
    let mut mags = Vec::new();
    for seq in [op.markov(), op.t_blocks(), op.s_blocks()] {
        for a in 0..m {
            for k in 0..seq.ncols() {
                mags.push(
                    (0..n)
                        .map(|j| {
                            let v = seq[(j * m + a, k)].abs();
                            if v.is_finite() {
                                v
                            } else {
                                f64::MAX
                            }
                        })
                        .collect(),
                );
            }
        }
    }
    mags
}

/// B(H) of the module docs: the longest power of two (at most N - H rounded up) for which the
/// tail envelopes after `head` lags vary by at most [`BLOCK_RANGE`] inside every block.
fn tail_block(mags: &[Vec<f64>], n: usize, head: usize) -> usize {
    let head = head.min(n);
    let rest = n - head;
    let mut block = rest.max(1).next_power_of_two();
    let mut env = vec![0.0_f64; rest];
    let (mut lo, mut hi) = (Vec::new(), Vec::new());
    for mag in mags {
        envelope(mag, head, &mut env);
        block = largest_within(&env, block, BLOCK_RANGE, &mut lo, &mut hi);
    }
    block
}

/// Estimated flops per channel pair of head H and tail blocks B (the module docs).
fn cost(n: usize, head: usize, block: usize) -> f64 {
    let (nf, hf, bf) = (n as f64, head as f64, block as f64);
    let k = ((n - head) as f64 / bf).ceil();
    let transforms = if k > 0.0 {
        20.0 * k * bf * (2.0 * bf).log2()
    } else {
        0.0
    };
    2.0 * hf * (nf - hf / 2.0) + transforms + 4.0 * k * k * bf
}

/// Estimated flops per channel pair of a column's tail: the input samples t < `start` and
/// t >= `end` against the tail lags directly, the rest by blocks of `block` samples (the module
/// docs).
fn column_cost(n: usize, head: usize, start: usize, end: usize, block: usize) -> f64 {
    let (rest, bf) = ((n - head) as f64, block as f64);
    let k = (rest / bf).ceil();
    let cut = rest - end as f64;
    2.0 * start as f64 * rest
        + cut * (cut + 1.0)
        + 20.0 * k * bf * (2.0 * bf).log2()
        + 4.0 * k * k * bf
}

/// Lengths of the last stretches of a column's input whose largest sample an end cut may be
/// placed after (each at most a quarter of the tail).
const END_CUTS: [usize; 4] = [16, 64, 256, 1024];

/// The tail envelope H'_l (l < N - H) of the module docs of |h| = `mag` after `head` lags.
fn envelope(mag: &[f64], head: usize, env: &mut [f64]) {
    let peak = mag.iter().fold(0.0_f64, |a, &b| a.max(b));
    let floor = peak * ENVELOPE_FLOOR;
    let tail = &mag[head..];
    let mut run = 0.0_f64;
    for (e, &v) in env.iter_mut().zip(tail).rev() {
        run = run.max(v);
        *e = run;
    }
    let mut run = 0.0_f64;
    for (e, &v) in env.iter_mut().zip(tail) {
        run = run.max(v);
        *e = e.min(run).max(floor);
    }
}

/// The largest power of two B <= `max_block` (a power of two) for which `env` varies by at most
/// a factor `range` inside every block of B samples (the blocks [qB, qB + B), the last one
/// partial; a block of zeros counts as within). A block within range has its halves within
/// range, so this is found bottom-up from B = 1 (always within) in O(len) work: the minima and
/// maxima of the blocks of 2B are those of pairs of blocks of B. `lo` and `hi` are scratch.
fn largest_within(
    env: &[f64],
    max_block: usize,
    range: f64,
    lo: &mut Vec<f64>,
    hi: &mut Vec<f64>,
) -> usize {
    // The envelopes hold no NaN (non-finite magnitudes enter as f64::MAX) and no negative
    // values, so plain comparisons give f64::min and f64::max.
    let (min, max) = (
        |a: f64, b: f64| if b < a { b } else { a },
        |a: f64, b: f64| if b > a { b } else { a },
    );
    let within = |l: f64, h: f64| h <= l * range || h == 0.0;
    if max_block < 2 {
        return max_block.max(1);
    }
    lo.clear();
    hi.clear();
    let pairs = env.chunks_exact(2);
    let odd = pairs.remainder().first().copied();
    for c in pairs {
        lo.push(min(c[0], c[1]));
        hi.push(max(c[0], c[1]));
    }
    if let Some(v) = odd {
        lo.push(v);
        hi.push(v);
    }
    let mut block = 2;
    loop {
        if !lo.iter().zip(hi.iter()).all(|(&l, &h)| within(l, h)) {
            return block / 2;
        }
        if block >= max_block {
            return block;
        }
        let len = lo.len();
        let next = len.div_ceil(2);
        for k in 0..next {
            let (a, b) = (2 * k, (2 * k + 1).min(len - 1));
            lo[k] = min(lo[a], lo[b]);
            hi[k] = max(hi[a], hi[b]);
        }
        lo.truncate(next);
        hi.truncate(next);
        block *= 2;
    }
}

/// `out[t] = max_{t' >= t} mag[t']`. The magnitudes hold no NaN (non-finite samples enter as
/// f64::MAX) and no negative values, so a plain comparison gives f64::max.
fn suffix_maxima(mag: &[f64], out: &mut [f64]) {
    let mut run = 0.0_f64;
    for (s, &v) in out.iter_mut().zip(mag).rev() {
        if v > run {
            run = v;
        }
        *s = run;
    }
}

/// The envelope X_t of an input's magnitudes `mag` with the samples t < `start` taken as zero
/// (the module docs): running maxima from both sides, min(max_{t' <= t} |x_t'|,
/// max_{t' >= t} |x_t'|) (the second read off `suffix`, the suffix maxima of `mag`), floored at
/// [`ENVELOPE_FLOOR`] times the peak, between the first and the last sample above that floor;
/// before the first and after the last such sample it is held at its value there (a start
/// from zero, samples zeroed below T0, a finite signal's end: no growth or decay). All zero if
/// no sample is above it.
fn input_envelope(mag: &[f64], suffix: &[f64], start: usize, env: &mut [f64]) {
    let peak = suffix.get(start).copied().unwrap_or(0.0);
    let floor = peak * ENVELOPE_FLOOR;
    let tail = &mag[start.min(mag.len())..];
    let (Some(first), Some(last)) = (
        tail.iter().position(|&v| v > floor).map(|t| t + start),
        tail.iter().rposition(|&v| v > floor).map(|t| t + start),
    ) else {
        env.fill(0.0);
        return;
    };
    // Beyond `last` every sample is at most the floor, below |x_last|: the suffix maxima of
    // [first, last] are those of the whole signal.
    // No NaN and no negative values (as in [`largest_within`]): plain comparisons.
    let mut run = 0.0_f64;
    for ((e, &v), &right) in env[first..=last]
        .iter_mut()
        .zip(&mag[first..=last])
        .zip(&suffix[first..=last])
    {
        if v > run {
            run = v;
        }
        let x = if run < right { run } else { right };
        *e = if floor > x { floor } else { x };
    }
    let (lo, hi) = (env[first], env[last]);
    env[..first].fill(lo);
    env[last + 1..].fill(hi);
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The specification of [`largest_within`]: halve from `max_block` until every block of
    /// `env` (the last one partial) varies by at most `range` (or is all zeros).
    fn halving(env: &[f64], mut block: usize, range: f64) -> usize {
        let within = |b: usize| {
            env.chunks(b).all(|c| {
                let (lo, hi) = c
                    .iter()
                    .fold((f64::INFINITY, 0.0_f64), |(l, h), &v| (l.min(v), h.max(v)));
                hi <= lo * range || hi == 0.0
            })
        };
        while block > 1 && !within(block) {
            block /= 2;
        }
        block
    }

    /// The specification of [`input_envelope`]: the samples below `start` set to zero, then
    /// the two-sided running maxima over [first, last] of the samples above the floor, held
    /// constant outside.
    fn envelope_spec(mag: &[f64], start: usize) -> Vec<f64> {
        let m: Vec<f64> = (0..mag.len())
            .map(|i| if i < start { 0.0 } else { mag[i] })
            .collect();
        let peak = m.iter().fold(0.0_f64, |a, &b| a.max(b));
        let floor = peak * ENVELOPE_FLOOR;
        let mut env = vec![0.0; m.len()];
        let (Some(first), Some(last)) = (
            m.iter().position(|&v| v > floor),
            m.iter().rposition(|&v| v > floor),
        ) else {
            return env;
        };
        for t in first..=last {
            let left = m[first..=t].iter().fold(0.0_f64, |a, &b| a.max(b));
            let right = m[t..=last].iter().fold(0.0_f64, |a, &b| a.max(b));
            env[t] = left.min(right).max(floor);
        }
        let (lo, hi) = (env[first], env[last]);
        env[..first].fill(lo);
        env[last + 1..].fill(hi);
        env
    }

    /// Magnitudes with the features the rules react to: runs of zeros, growth and decay over
    /// many orders of magnitude, oscillation, f64::MAX for non-finite samples.
    fn magnitudes() -> impl Strategy<Value = Vec<f64>> {
        prop::collection::vec(
            prop_oneof![
                3 => (-30.0_f64..30.0).prop_map(|e| 10f64.powf(e)),
                1 => Just(0.0),
                1 => 0.0_f64..1.0,
                1 => Just(f64::MAX),
            ],
            0..300,
        )
    }

    /// The spectral products give the bits of `num_complex`'s `z += h * x * sign` (what the
    /// kernel computed before they were written out) on every instruction-set path.
    #[test]
    fn spectral_products_are_num_complex_products_on_every_path() {
        let v = |k: usize| ((k as f64 * 0.618).sin() * 1e4).fract() * 3.0;
        for len in [0, 1, 3, 4, 5, 17, 64, 1025] {
            let c = |o: usize| -> Vec<Complex<f64>> {
                (0..len)
                    .map(|k| Complex::new(v(k + o), v(k + o + 7_000)))
                    .collect()
            };
            let (h, x, start) = (c(1), c(2_000), c(4_000));
            for sign in [1.0, -1.0] {
                let mut want = start.clone();
                for ((z, hz), xz) in want.iter_mut().zip(&h).zip(&x) {
                    *z += hz * xz * sign;
                }
                let bits = |a: &[Complex<f64>]| -> Vec<(u64, u64)> {
                    a.iter().map(|z| (z.re.to_bits(), z.im.to_bits())).collect()
                };
                let mut got = start.clone();
                spectral_product(&mut got, &h, &x, sign);
                assert_eq!(bits(&got), bits(&want), "len {len}");
                let mut portable = start.clone();
                spectral_product_portable(&mut portable, &h, &x, sign);
                assert_eq!(bits(&portable), bits(&want), "len {len}");
            }
        }
    }

    proptest! {
        /// The bottom-up search gives what halving from the top gives, for every block bound
        /// and range.
        #[test]
        fn largest_within_is_the_halving_search(
            env in magnitudes(),
            level in 0u32..10,
            range in prop_oneof![Just(16.0), Just(2.0), Just(1.0)],
        ) {
            let max_block = 1usize << level;
            let (mut lo, mut hi) = (Vec::new(), Vec::new());
            prop_assert_eq!(
                largest_within(&env, max_block, range, &mut lo, &mut hi),
                halving(&env, max_block, range)
            );
        }

        /// The envelope from the magnitudes and their suffix maxima, for any start, is the
        /// specification's, value for value.
        #[test]
        fn input_envelope_is_its_specification(mag in magnitudes(), start_frac in 0.0_f64..1.2) {
            let start = ((mag.len() as f64) * start_frac) as usize;
            let mut suffix = vec![0.0; mag.len()];
            let mut run = 0.0_f64;
            for (s, &v) in suffix.iter_mut().zip(&mag).rev() {
                run = run.max(v);
                *s = run;
            }
            let mut env = vec![f64::NAN; mag.len()];
            input_envelope(&mag, &suffix, start, &mut env);
            let want = envelope_spec(&mag, start);
            prop_assert_eq!(
                env.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }
}
