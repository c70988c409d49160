//! Whole trials of a block of jobs in SIMD lanes, lane-major from the first trial to the last.
//!
//! The kernel's passes ([`super::StateSpaceLanes`] as a [`crate::kernel::TrialKernel`]) take
//! job-major columns, transpose them into lanes, recur and transpose back; the runner then
//! forms the next input and the norms job by job. For deterministic jobs the runner instead
//! keeps a block of [`LaneBlock`] buffers in lane order for all of a job's trials and calls
//! [`super::StateSpaceLanes::lane_first`] and [`super::StateSpaceLanes::lane_next`], which do
//! in one pass over the samples what the job-major path does in five: the learning input w of
//! the next trial (fused multiply-adds from u_k), the closed-loop recursion from [w; r]
//! ([`super::step`], the same per-sample code as the kernel's stacked pass), which gives
//! e_{k+1} and u_{k+1} = w + K2 e_{k+1} directly, the check that u is finite and the sums of
//! the L1, L2 and sup norms. Every operation is the job-major path's (which runs the stacked
//! pass for this kernel: [`crate::kernel::TrialKernel::prefers_stacked`]), on the same
//! operands in the same order, so the results are bit-identical to it (tested in
//! `tests/kernels.rs`).

use super::{recur, step, Coefficients, Dynamic, Fixed, Isa, Lanes, Mode, PerIsa, Shape};
use super::{RunnerLanes, StateSpaceLanes, StepRows, TAIL_LANES};
use super::{StepCoefficients, LOCAL_COEFFICIENTS};

/// The learning law's switches of one trial, the same for every lane of a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct LaneLaw {
    /// Lead lam: w(i) reads the errors at sample i + lam.
    pub(crate) lam: usize,
    /// Whether the Ld1 e_{k-1} term is applied (false: e_0 = 0 in the first update).
    pub(crate) use_prev: bool,
    /// e_{k-1} is e_k (e_0 := e_1 in the first update).
    pub(crate) prev_is_cur: bool,
    /// The PD term Kd / dt (e_k(i + lam) - e_k(i + lam - 1)) is applied.
    pub(crate) has_kd: bool,
}

/// Per-lane partial sums of one trial's error norms: element i of the per-sample maxima goes to
/// accumulator i mod 4 as in [`crate::norm`]'s slice sums; the controllable part (i >= lam)
/// counts from lam.
#[derive(Debug, Clone)]
struct NormAcc<const W: usize> {
    l1: [[f64; W]; 4],
    l2: [[f64; W]; 4],
    max: [f64; W],
    ctrl_l1: [[f64; W]; 4],
    ctrl_l2: [[f64; W]; 4],
    ctrl_max: [f64; W],
    /// Maximum over the first lam samples, and their sum (NaN iff one of them is NaN).
    unc_max: [f64; W],
    unc_sum: [f64; W],
    /// Sum of the trial's inputs: finite when every input is (if it is not, the inputs are
    /// checked one by one: a sum of finite inputs may overflow).
    u_sum: [f64; W],
}

impl<const W: usize> NormAcc<W> {
    fn new() -> Self {
        let z = [0.0; W];
        Self {
            l1: [z; 4],
            l2: [z; 4],
            max: z,
            ctrl_l1: [z; 4],
            ctrl_l2: [z; 4],
            ctrl_max: z,
            unc_max: z,
            unc_sum: z,
            u_sum: z,
        }
    }

    /// The norm sums of a whole trial's errors `e` (N m rows), after the trial's pass: over
    /// all samples, and for lam > 0 over the controllable and the uncontrollable samples; in
    /// groups of `G` lanes ([`SumLanes`] of the instruction set) where `G` divides `W`.
    #[inline(always)]
    fn add_trial<S: Shape, const G: usize>(&mut self, sh: S, e: &[[f64; W]], n: usize, lam: usize) {
        if W % G == 0 {
            self.add_trial_in::<S, G>(sh, e, n, lam);
        } else {
            self.add_trial_in::<S, SUM_LANES_NARROW>(sh, e, n, lam);
        }
    }

    /// [`Self::add_trial`] over groups of `G` lanes (`G` divides `W`).
    #[inline(always)]
    fn add_trial_in<S: Shape, const G: usize>(
        &mut self,
        sh: S,
        e: &[[f64; W]],
        n: usize,
        lam: usize,
    ) {
        for g in (0..W).step_by(G) {
            let all = range_sums::<S, W, G>(sh, e, g, 0, n);
            store(&mut self.l1, &mut self.l2, &mut self.max, g, all);
            if lam > 0 {
                let ctrl = range_sums::<S, W, G>(sh, e, g, lam, n);
                store(
                    &mut self.ctrl_l1,
                    &mut self.ctrl_l2,
                    &mut self.ctrl_max,
                    g,
                    ctrl,
                );
                let unc = range_sums::<S, W, G>(sh, e, g, 0, lam);
                let unc_sum = add(&add(&unc.0[0], &unc.0[1]), &add(&unc.0[2], &unc.0[3]));
                self.unc_max[g..g + G].copy_from_slice(&unc.2);
                self.unc_sum[g..g + G].copy_from_slice(&unc_sum);
            }
        }
    }

    #[inline(always)]
    fn add_input(&mut self, u: &[f64; W]) {
        self.u_sum = add(&self.u_sum, u);
    }
}

/// Lanes summed together in [`range_sums`], per instruction set: its 12 accumulators (four
/// sums, four sums of squares, four maxima) of a group stay in registers. With AVX-512, 16
/// lanes (24 of the 32 zmm registers; two independent vectors keep both vector units busy, and
/// groups of 8 lanes ran 1.8x slower in a C model of this pass). With AVX2, 4 lanes (12 of the
/// 16 ymm registers): 16 lanes needed 48 and spilled; on an AMD EPYC (Zen 3) host, 20
/// interleaved `runner_cpu 20 201` runs gave a median of 327 ns per trial (minimum 305)
/// against 436 ns (331) with 16. Without AVX2, 4 as well: two NEON registers per accumulator
/// fit aarch64's 32 (SSE2's 16 spill some; x86_64 without AVX2 and FMA is rare).
struct SumLanes;

impl PerIsa for SumLanes {
    const BASELINE: usize = 4;
    const AVX2: usize = 4;
    const AVX512: usize = 16;
}

/// The group width of blocks that the instruction set's [`SumLanes`] does not divide (one
/// 512-bit vector: the 8-lane tail blocks with AVX-512).
const SUM_LANES_NARROW: usize = 8;

/// Partial sums (4 accumulators, element i of the range to accumulator (i - start) mod 4, as
/// the norm module's slice sums) of the per-sample maxima, and of their squares, and their
/// maximum, over samples `start..end` of lanes `g..g + G`.
#[allow(clippy::type_complexity)]
#[inline(always)]
fn range_sums<S: Shape, const W: usize, const G: usize>(
    sh: S,
    e: &[[f64; W]],
    g: usize,
    start: usize,
    end: usize,
) -> ([[f64; G]; 4], [[f64; G]; 4], [f64; G]) {
    let z = [0.0; G];
    // Four running maxima (one per accumulator), so no chain of dependent maxima runs through
    // every sample. Combining them in any order gives the same bits: `max` never takes a NaN
    // (`b > a` is false for one), and every operand is >= +0.
    let (mut s, mut sq, mut mx) = ([z; 4], [z; 4], [z; 4]);
    let mut i = start;
    while i + 4 <= end {
        for q in 0..4 {
            let a = maxima::<S, W, G>(sh, e, g, i + q);
            s[q] = add(&s[q], &a);
            sq[q] = add(&sq[q], &mul(&a, &a));
            mx[q] = max(&mx[q], &a);
        }
        i += 4;
    }
    for q in 0..end - i {
        let a = maxima::<S, W, G>(sh, e, g, i + q);
        s[q] = add(&s[q], &a);
        sq[q] = add(&sq[q], &mul(&a, &a));
        mx[q] = max(&mx[q], &a);
    }
    (s, sq, max(&max(&mx[0], &mx[1]), &max(&mx[2], &mx[3])))
}

/// a = max_j |e_j(i)| of lanes `g..g + G` (NaN if a component is NaN), as
/// `norm::sample_maxima`.
#[inline(always)]
fn maxima<S: Shape, const W: usize, const G: usize>(
    sh: S,
    e: &[[f64; W]],
    g: usize,
    i: usize,
) -> [f64; G] {
    let m = sh.m();
    let mut a = [0.0; G];
    if m == 1 {
        for l in 0..G {
            a[l] = e[i][g + l].abs();
        }
    } else {
        for row in &e[i * m..(i + 1) * m] {
            for l in 0..G {
                let x = row[g + l].abs();
                a[l] = if x > a[l] || x.is_nan() { x } else { a[l] };
            }
        }
    }
    a
}

/// Writes [`range_sums`] of lanes `g..g + G` into accumulators.
#[allow(clippy::type_complexity)]
#[inline(always)]
fn store<const W: usize, const G: usize>(
    l1: &mut [[f64; W]; 4],
    l2: &mut [[f64; W]; 4],
    max: &mut [f64; W],
    g: usize,
    (s, sq, mx): ([[f64; G]; 4], [[f64; G]; 4], [f64; G]),
) {
    for q in 0..4 {
        l1[q][g..g + G].copy_from_slice(&s[q]);
        l2[q][g..g + G].copy_from_slice(&sq[q]);
    }
    max[g..g + G].copy_from_slice(&mx);
}

/// One lane's norm sums of a part of a trial (see [`LaneBlock::sums`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LaneSums {
    /// The direct L1 sum of the per-sample maxima, combined as `(s0 + s1) + (s2 + s3)`.
    pub(crate) l1: f64,
    /// The direct sum of squares, combined the same way.
    pub(crate) l2: f64,
    /// The largest per-sample maximum, NaN if one was NaN.
    pub(crate) sup: f64,
}

/// [`LaneSums`] of every lane of a block, a field per array.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BlockSums<const W: usize> {
    /// The direct L1 sums.
    pub(crate) l1: [f64; W],
    /// The direct sums of squares.
    pub(crate) l2: [f64; W],
    /// The largest per-sample maxima, NaN where one was NaN.
    pub(crate) sup: [f64; W],
}

/// Lane-major buffers of one block of `W` jobs (a row per sample and channel, a column per
/// lane) and the per-lane gains. Lanes without a job hold zeros and compute zeros.
#[derive(Debug, Clone)]
pub(crate) struct LaneBlock<const W: usize> {
    /// Inputs u_k (N r rows); trial k's pass replaces them with u_{k+1}.
    pub(crate) u: Vec<[f64; W]>,
    /// The errors of the trial before `e_new` (N m rows). A pass reads e_{k-1}(i + lam) from it
    /// and then writes e_{k+1}(i) over row i, which it has already read: the stores go to lines
    /// just loaded (still in L1), where a third buffer's stores missed L1 on every line.
    e_old: Vec<[f64; W]>,
    /// The trial just computed (N m rows).
    pub(crate) e_new: Vec<[f64; W]>,
    /// The reference term r = yd - O x0 (N m rows), constant over the trials.
    pub(crate) r: Vec<[f64; W]>,
    /// Row-major r x m gains Ld1, K1, Kd / dt per lane.
    pub(crate) ld1: Vec<[f64; W]>,
    pub(crate) k1: Vec<[f64; W]>,
    pub(crate) kd: Vec<[f64; W]>,
    acc: NormAcc<W>,
    n_samples: usize,
    m: usize,
}

impl<const W: usize> LaneBlock<W> {
    /// Zeroed buffers for `n_samples` samples of an `m`-output, `r`-input plant.
    pub(crate) fn new(n_samples: usize, m: usize, r: usize) -> Self {
        let rows = |k: usize| vec![[0.0; W]; k];
        Self {
            u: rows(n_samples * r),
            e_old: rows(n_samples * m),
            e_new: rows(n_samples * m),
            r: rows(n_samples * m),
            ld1: rows(r * m),
            k1: rows(r * m),
            kd: rows(r * m),
            acc: NormAcc::new(),
            n_samples,
            m,
        }
    }

    /// Whether the buffers are sized for `n_samples` samples of an `m`-output, `r`-input plant
    /// (a block can then be reused: [`Self::clear_lane`] and the runner's fill decide what it
    /// holds, and every error buffer is computed before it is read).
    pub(crate) fn fits(&self, n_samples: usize, m: usize, r: usize) -> bool {
        self.n_samples == n_samples && self.m == m && self.u.len() == n_samples * r
    }

    /// Zeroes what lane `l`'s next trials read (inputs, errors, r, gains), so a lane whose
    /// job stopped computes zeros (never denormals or NaNs) while the block's other jobs run on.
    pub(crate) fn clear_lane(&mut self, l: usize) {
        zero_lane(
            l,
            [
                &mut self.u,
                &mut self.e_old,
                &mut self.e_new,
                &mut self.r,
                &mut self.ld1,
                &mut self.k1,
                &mut self.kd,
            ],
        );
    }

    /// Zeroes lane `l`'s reference term, initial input and gains: a lane without a job.
    pub(crate) fn clear_inputs(&mut self, l: usize) {
        zero_lane(
            l,
            [
                &mut self.r,
                &mut self.u,
                &mut self.ld1,
                &mut self.k1,
                &mut self.kd,
            ],
        );
    }

    /// Lane `l`'s norm sums of the trial just computed over all samples or (`controllable`)
    /// the samples i >= lam (the same sums for lam = 0).
    pub(crate) fn sums(&self, l: usize, controllable: bool, lam: usize) -> LaneSums {
        let a = &self.acc;
        let (l1, l2, max) = if controllable && lam > 0 {
            (&a.ctrl_l1, &a.ctrl_l2, &a.ctrl_max)
        } else {
            (&a.l1, &a.l2, &a.max)
        };
        let l1 = (l1[0][l] + l1[1][l]) + (l1[2][l] + l1[3][l]);
        let l2 = (l2[0][l] + l2[1][l]) + (l2[2][l] + l2[3][l]);
        // The maxima are >= 0, so the L1 sum is NaN exactly when one of them is.
        LaneSums {
            l1,
            l2,
            sup: if l1.is_nan() { f64::NAN } else { max[l] },
        }
    }

    /// [`Self::sums`] of every lane at once (the lane path's bookkeeping of a whole block).
    pub(crate) fn block_sums(&self, controllable: bool, lam: usize) -> BlockSums<W> {
        let a = &self.acc;
        let (l1, l2, max) = if controllable && lam > 0 {
            (&a.ctrl_l1, &a.ctrl_l2, &a.ctrl_max)
        } else {
            (&a.l1, &a.l2, &a.max)
        };
        let mut out = BlockSums {
            l1: [0.0; W],
            l2: [0.0; W],
            sup: [0.0; W],
        };
        for l in 0..W {
            out.l1[l] = (l1[0][l] + l1[1][l]) + (l1[2][l] + l1[3][l]);
            out.l2[l] = (l2[0][l] + l2[1][l]) + (l2[2][l] + l2[3][l]);
            out.sup[l] = if out.l1[l].is_nan() { f64::NAN } else { max[l] };
        }
        out
    }

    /// [`Self::uncontrollable_sup`] of every lane at once.
    pub(crate) fn uncontrollable_sups(&self) -> [f64; W] {
        let mut out = [0.0; W];
        for (o, (s, m)) in out
            .iter_mut()
            .zip(self.acc.unc_sum.iter().zip(&self.acc.unc_max))
        {
            *o = if s.is_nan() { f64::NAN } else { *m };
        }
        out
    }

    /// Lane `l`'s sup over the first lam samples of the trial just computed (0 for lam = 0).
    pub(crate) fn uncontrollable_sup(&self, l: usize) -> f64 {
        if self.acc.unc_sum[l].is_nan() {
            f64::NAN
        } else {
            self.acc.unc_max[l]
        }
    }

    /// Whether every input of lane `l`'s trial just computed is finite.
    pub(crate) fn inputs_finite(&self, l: usize) -> bool {
        self.acc.u_sum[l].is_finite() || self.u.iter().all(|row| row[l].is_finite())
    }

    /// The per-sample maxima of lane `l`'s trial just computed, as [`crate::norm::sample_maxima`].
    pub(crate) fn sample_maxima(&self, l: usize, out: &mut [f64]) {
        let m = self.m;
        for (i, o) in out.iter_mut().enumerate().take(self.n_samples) {
            let mut a = 0.0_f64;
            for row in &self.e_new[i * m..(i + 1) * m] {
                let x = row[l].abs();
                a = if x > a || x.is_nan() { x } else { a };
            }
            *o = a;
        }
    }
}

/// Sets lane `l` of every row of `bufs` to zero.
fn zero_lane<const W: usize, const B: usize>(l: usize, bufs: [&mut Vec<[f64; W]>; B]) {
    for buf in bufs {
        for row in buf.iter_mut() {
            row[l] = 0.0;
        }
    }
}

/// Trial 1 of a block: e_1 = r - G u_1, the norms and the input check.
#[inline(always)]
fn first<S: Shape, const W: usize, const G: usize>(
    sh: S,
    k: &Coefficients,
    blk: &mut LaneBlock<W>,
    lam: usize,
    small: &mut [[f64; W]],
) {
    let n = blk.n_samples;
    let (m, ni) = (sh.m(), sh.r());
    let lanes = Lanes {
        w: &blk.u,
        r: &blk.r,
        e: &mut blk.e_new,
        small,
    };
    recur(sh, k, Mode::Open, true, true, n, lanes);
    blk.acc = NormAcc::new();
    blk.acc.add_trial::<S, G>(sh, &blk.e_new[..n * m], n, lam);
    for u in &blk.u[..n * ni] {
        blk.acc.add_input(u);
    }
}

/// Trial k + 1 >= 2 of a block, one pass over the samples (see the module docs):
/// w = u_k + K1 e_k + Ld1 e_{k-1} + Kd Δe_k (shifted by lam, fused multiply-adds from u_k),
/// then the closed loop from [w; r] gives e_{k+1} and u_{k+1} = w + K2 e_{k+1}, then the norms.
/// The samples i < N - lam form w from the errors at i + lam; the last lam samples have no such
/// errors and take w = u_k. The new errors overwrite `e_old` row by row (row i after row
/// i + lam >= i was read), and the two error buffers swap at the end, so `e_new` then holds
/// e_{k+1} and `e_old` e_k. The law's switches stay run-time tests (they never change within a
/// pass, so they predict perfectly): as constants they multiplied the monomorphised copies of
/// this loop by six and the crate's release build time by seven, for no speed.
#[inline(always)]
fn next<S: Shape, const W: usize, const G: usize>(
    sh: S,
    k: &Coefficients,
    blk: &mut LaneBlock<W>,
    law: LaneLaw,
    small: &mut [[f64; W]],
) {
    let zero = [0.0; W];
    let n = blk.n_samples;
    let (m, ni) = (sh.m(), sh.r());
    let lam = law.lam;
    let mut buf = [0.0; LOCAL_COEFFICIENTS];
    let k = k.local(sh, &mut buf);
    let (step_rows, w) = small.split_at_mut(2 * sh.n() + 2 * m + ni);
    let w = &mut w[..ni];
    let mut rows = StepRows::split(sh, step_rows);
    rows.x.fill(zero);
    // `acc` is not cleared: the pass writes every sum it holds (the controllable and
    // uncontrollable ones for lam > 0; for lam = 0 they keep the zeros of trial 1, unread).
    let LaneBlock {
        u,
        e_old,
        e_new,
        r,
        ld1,
        k1,
        kd,
        acc,
        ..
    } = blk;
    let (ld1, k1, kd) = (&ld1[..ni * m], &k1[..ni * m], &kd[..ni * m]);
    let learned = n.saturating_sub(lam);
    let (u, r) = (&mut u[..n * ni], &r[..n * m]);
    // e_k, and the buffer holding e_{k-1} that receives e_{k+1}.
    let (e_cur, out) = (&e_new[..n * m], &mut e_old[..n * m]);
    // The input sum lives in a local (registers), not in `acc`, through the sample loop.
    let mut u_sum = zero;
    let mut samples = u.chunks_exact_mut(ni).zip(r.chunks_exact(m)).enumerate();
    for (i, (ui, ri)) in samples.by_ref().take(learned) {
        // w(i) = u_k(i) + the learning terms, formed in locals.
        let src = i + lam;
        let ec = &e_cur[src * m..(src + 1) * m];
        for kk in 0..ni {
            let mut wk = ui[kk];
            let row = kk * m;
            for a in 0..m {
                wk = fused(&wk, &k1[row + a], &ec[a]);
            }
            if law.use_prev {
                let ep = if law.prev_is_cur { ec } else { &out[src * m..] };
                for a in 0..m {
                    wk = fused(&wk, &ld1[row + a], &ep[a]);
                }
            }
            if law.has_kd {
                for a in 0..m {
                    let before = if src > 0 {
                        e_cur[(src - 1) * m + a]
                    } else {
                        zero
                    };
                    wk = fused(&wk, &kd[row + a], &sub(&ec[a], &before));
                }
            }
            w[kk] = wk;
        }
        let ei = &mut out[i * m..(i + 1) * m];
        advance(sh, &k, w, ri, &mut rows, ei, ui, &mut u_sum);
    }
    for (i, (ui, ri)) in samples {
        w.copy_from_slice(ui);
        let ei = &mut out[i * m..(i + 1) * m];
        advance(sh, &k, w, ri, &mut rows, ei, ui, &mut u_sum);
    }
    acc.u_sum = u_sum;
    acc.add_trial::<S, G>(sh, out, n, lam);
    std::mem::swap(e_old, e_new);
}

/// One sample of [`next`] from its learning input `w`: the closed-loop step, then e(i) into
/// `ei`, u_{k+1}(i) into `ui` and onto the input sum.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn advance<S: Shape, const W: usize>(
    sh: S,
    k: &StepCoefficients<'_>,
    w: &[[f64; W]],
    ri: &[[f64; W]],
    rows: &mut StepRows<'_, W>,
    ei: &mut [[f64; W]],
    ui: &mut [[f64; W]],
    u_sum: &mut [f64; W],
) {
    step(sh, k, Mode::Closed, true, true, w, ri, rows);
    ei.copy_from_slice(rows.ev);
    for (uk, new) in ui[..sh.r()].iter_mut().zip(rows.u.iter()) {
        *uk = *new;
        *u_sum = add(u_sum, new);
    }
}

/// `a + b` in every lane.
#[inline(always)]
fn add<const W: usize>(a: &[f64; W], b: &[f64; W]) -> [f64; W] {
    let mut o = [0.0; W];
    for l in 0..W {
        o[l] = a[l] + b[l];
    }
    o
}

/// `a - b` in every lane.
#[inline(always)]
fn sub<const W: usize>(a: &[f64; W], b: &[f64; W]) -> [f64; W] {
    let mut o = [0.0; W];
    for l in 0..W {
        o[l] = a[l] - b[l];
    }
    o
}

/// `a * b` in every lane.
#[inline(always)]
fn mul<const W: usize>(a: &[f64; W], b: &[f64; W]) -> [f64; W] {
    let mut o = [0.0; W];
    for l in 0..W {
        o[l] = a[l] * b[l];
    }
    o
}

/// `acc + g * x` in every lane, rounded once (`mul_add`, as the job-major path's learning input).
#[inline(always)]
fn fused<const W: usize>(acc: &[f64; W], g: &[f64; W], x: &[f64; W]) -> [f64; W] {
    let mut o = [0.0; W];
    for l in 0..W {
        o[l] = g[l].mul_add(x[l], acc[l]);
    }
    o
}

/// The larger of `a` and `b` in every lane (`b` where `b > a`, else `a`, as the norms' maxima).
#[inline(always)]
fn max<const W: usize>(a: &[f64; W], b: &[f64; W]) -> [f64; W] {
    let mut o = [0.0; W];
    for l in 0..W {
        o[l] = if b[l] > a[l] { b[l] } else { a[l] };
    }
    o
}

/// Which trial of a block to run.
#[derive(Clone, Copy)]
enum Which {
    First { lam: usize },
    Next(LaneLaw),
}

/// Runs `which` on a block with the plant's shape monomorphised for the common small shapes
/// (the per-sample rows then live in registers), as the kernel's passes do; the norm sums in
/// groups of `G` lanes ([`SumLanes`]).
#[inline(always)]
fn body<const W: usize, const G: usize>(k: &Coefficients, blk: &mut LaneBlock<W>, which: Which) {
    macro_rules! fixed {
        ($($n:literal, $m:literal, $r:literal);*) => {
            match (k.n, k.m, k.r) {
                $(($n, $m, $r) => {
                    let mut small = [[0.0; W]; 2 * $n + 2 * $m + 2 * $r];
                    run::<_, W, G>(Fixed::<$n, $m, $r>, k, blk, which, &mut small)
                })*
                (n, m, r) => {
                    let mut small = vec![[0.0; W]; 2 * n + 2 * m + 2 * r];
                    run::<_, W, G>(Dynamic { n, m, r }, k, blk, which, &mut small)
                }
            }
        };
    }
    fixed!(1, 1, 1; 2, 1, 1; 3, 1, 1; 4, 1, 1; 2, 2, 2; 3, 2, 2; 4, 2, 2)
}

#[inline(always)]
fn run<S: Shape, const W: usize, const G: usize>(
    sh: S,
    k: &Coefficients,
    blk: &mut LaneBlock<W>,
    which: Which,
    small: &mut [[f64; W]],
) {
    match which {
        Which::First { lam } => first::<S, W, G>(sh, k, blk, lam, small),
        Which::Next(law) => next::<S, W, G>(sh, k, blk, law, small),
    }
}

/// Whether blocks of `w` lanes are compiled for `isa`'s vector path, the runner's lane trials and
/// the kernel's passes (and the runner's bookkeeping of those blocks) alike: for the blocks they
/// use there (full blocks of [`RunnerLanes`]
/// lanes, and the tail blocks). The other pairs (AVX2 with 32 lanes, AVX-512 with 16) run the
/// baseline path, which gives the same bits: compiling every width for every path doubled
/// ilc-core's release build time.
pub(crate) const fn lane_path_compiled(isa: Isa, w: usize) -> bool {
    w == TAIL_LANES || w == isa.select::<RunnerLanes>()
}

isa_dispatch!(
    /// [`body`] on the widest instruction set the CPU has.
    fn dispatch => body<SumLanes>(k: &Coefficients, blk: &mut LaneBlock<W>, which: Which)
        if lane_path_compiled
);

impl StateSpaceLanes {
    /// Trial 1 of a lane block from its `r` and `u` (u_1): e_1 = r - G u_1 into `e_new`,
    /// its norm sums and input check (lead `lam`).
    pub(crate) fn lane_first<const W: usize>(&self, blk: &mut LaneBlock<W>, lam: usize) {
        dispatch(self.isa, &self.k, blk, Which::First { lam })
    }

    /// The next trial of a lane block: e_{k+1} into `e_new` (e_k moves to the block's older buffer),
    /// u_{k+1} into `u`, norm sums and input check.
    pub(crate) fn lane_next<const W: usize>(&self, blk: &mut LaneBlock<W>, law: LaneLaw) {
        dispatch(self.isa, &self.k, blk, Which::Next(law))
    }
}
