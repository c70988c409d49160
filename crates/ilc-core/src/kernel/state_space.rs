//! The state-space recursion kernel: the closed loop with current-trial feedback is itself
//! a state-space system, so a trial is one pass over the N samples, O(N n (n + r + m)) work
//! and O(n) state per job, with no lifted matrix at all.
//!
//! With the free response folded into the reference term r (the runner passes
//! r = yd - O x0 - v), every trial starts from x = 0 and, per sample i,
//!
//! ```text
//! (I + D K2) e(i) = r(i) - C x(i) - D w(i),   u(i) = w(i) + K2 e(i),   x(i+1) = Ad x(i) + Bd u(i)
//! ```
//!
//! which is e = S r - T w exactly (forward substitution of the lifted system, sample by sample).
//!
//! Jobs advance in blocks of [`LANES`] (with AVX-512) or [`NARROW_LANES`] (otherwise). A block of
//! job columns is first transposed into lane-major workspaces (sample-major rows of a block's
//! jobs), the recursion then runs on contiguous `[f64; W]` arrays that the compiler turns into
//! SIMD instructions (the per-sample chain
//! C x -> e -> u -> x' of one job is serial, so many independent lanes are what keeps the FMA
//! units busy), and the result is transposed back. The common small shapes (n <= 4 states, SISO,
//! and 2 x 2 with n <= 4) are monomorphised, so their loops are fully unrolled with no bounds
//! checks; other shapes run the same code with run-time sizes. Lanes never interact and a short
//! last block is padded with zero lanes, so a job's arithmetic is the same whatever its
//! neighbours and its position in the batch. The per-sample arithmetic ([`step`]) is written
//! once: the trait's passes and the runner's whole-trial lane passes ([`lane_trial`], used for
//! deterministic jobs, with no transposes at all) both run it.

use super::TrialKernel;
use crate::operator::Operator;
use faer::{MatMut, MatRef, Par};

pub(super) const NAME: &str = "state-space";

/// Jobs advanced together in one full lane block with AVX-512, by the kernel's passes and the
/// runner's lane path alike (see `RunnerLanes`).
pub const LANES: usize = 32;

/// Jobs in one full lane block without AVX-512 (see `RunnerLanes`).
pub(crate) const NARROW_LANES: usize = 16;

/// Width of the blocks that take the jobs left over after the full blocks (a lone job pays for
/// this many lanes, not [`LANES`]).
pub const TAIL_LANES: usize = 8;

/// What one recursion pass computes.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// e = r - G u (no feedback): `w` is u.
    Open,
    /// e = S r - T w (feedback through K2).
    Closed,
}

/// Sizes of the recursion: states, outputs, inputs. Implemented by compile-time shapes (so the
/// loops unroll) and by a run-time shape (the fallback); the recursion is written once over it.
trait Shape: Copy {
    fn n(self) -> usize;
    fn m(self) -> usize;
    fn r(self) -> usize;
}

#[derive(Clone, Copy)]
struct Fixed<const N: usize, const M: usize, const R: usize>;

impl<const N: usize, const M: usize, const R: usize> Shape for Fixed<N, M, R> {
    #[inline(always)]
    fn n(self) -> usize {
        N
    }
    #[inline(always)]
    fn m(self) -> usize {
        M
    }
    #[inline(always)]
    fn r(self) -> usize {
        R
    }
}

#[derive(Clone, Copy)]
struct Dynamic {
    n: usize,
    m: usize,
    r: usize,
}

impl Shape for Dynamic {
    #[inline(always)]
    fn n(self) -> usize {
        self.n
    }
    #[inline(always)]
    fn m(self) -> usize {
        self.m
    }
    #[inline(always)]
    fn r(self) -> usize {
        self.r
    }
}

/// The plant's matrices and the loop gains, flattened row-major.
#[derive(Debug, Clone)]
struct Coefficients {
    n: usize,
    m: usize,
    r: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
    k2: Vec<f64>,
    m0_inv: Vec<f64>,
}

/// Room for the coefficients of every monomorphised shape on the stack (n <= 4, m, r <= 2:
/// at most 44 values).
const LOCAL_COEFFICIENTS: usize = 48;

/// The coefficients one pass reads, cut to its shape. Built once per pass by
/// [`Coefficients::local`]: from a copy on the stack when they fit, which no store of the pass
/// can reach, so the compiler loads each one once instead of re-reading the plant's vectors
/// through their pointers after every store of the sample loop.
#[derive(Clone, Copy)]
struct StepCoefficients<'a> {
    a: &'a [f64],
    b: &'a [f64],
    c: &'a [f64],
    d: &'a [f64],
    k2: &'a [f64],
    m0_inv: &'a [f64],
}

impl Coefficients {
    /// The coefficients for shape `sh` (which must be this plant's), copied into `buf` when
    /// they fit (see [`StepCoefficients`]); the same values either way.
    #[inline(always)]
    fn local<'a, S: Shape>(
        &'a self,
        sh: S,
        buf: &'a mut [f64; LOCAL_COEFFICIENTS],
    ) -> StepCoefficients<'a> {
        let (n, m, r) = (sh.n(), sh.m(), sh.r());
        let parts = [
            &self.a[..n * n],
            &self.b[..n * r],
            &self.c[..m * n],
            &self.d[..m * r],
            &self.k2[..r * m],
            &self.m0_inv[..m * m],
        ];
        let total: usize = parts.iter().map(|p| p.len()).sum();
        if total > LOCAL_COEFFICIENTS {
            let [a, b, c, d, k2, m0_inv] = parts;
            return StepCoefficients {
                a,
                b,
                c,
                d,
                k2,
                m0_inv,
            };
        }
        let mut at = 0;
        for p in parts {
            buf[at..at + p.len()].copy_from_slice(p);
            at += p.len();
        }
        let buf: &'a [f64; LOCAL_COEFFICIENTS] = buf;
        let (a, rest) = buf.split_at(n * n);
        let (b, rest) = rest.split_at(n * r);
        let (c, rest) = rest.split_at(m * n);
        let (d, rest) = rest.split_at(m * r);
        let (k2, rest) = rest.split_at(r * m);
        let m0_inv = &rest[..m * m];
        StepCoefficients {
            a,
            b,
            c,
            d,
            k2,
            m0_inv,
        }
    }
}

/// Instruction sets the recursion is compiled for, detected once per kernel (the vector paths
/// need FMA too). Only the vector width changes: the arithmetic is the same IEEE operations in
/// the same order (the recursion's multiply-adds are explicit `mul_add`s, correctly rounded on
/// every path, and Rust never contracts a separate `a + b * c`), so every path gives
/// bit-identical results.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            // The recursion's multiply-adds are fused: both paths need FMA as well.
            let fma = std::arch::is_x86_feature_detected!("fma");
            if fma && std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if fma && std::arch::is_x86_feature_detected!("avx2") {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    }

    /// `P`'s constant for this instruction set (for choices made at run time).
    const fn select<P: PerIsa>(self) -> usize {
        match self {
            Isa::Baseline => P::BASELINE,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => P::AVX2,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => P::AVX512,
        }
    }
}

/// A constant chosen per instruction set (see `isa_dispatch!`): a blocking width that fits the
/// path's register file. Results never depend on it.
trait PerIsa {
    /// Without AVX2 (SSE2 on x86_64, or another architecture).
    const BASELINE: usize;
    /// AVX2 with FMA: 16 256-bit registers.
    const AVX2: usize;
    /// AVX-512F with FMA: 32 512-bit registers.
    const AVX512: usize;
}

/// The width of the full lane blocks, per instruction set: of the runner's lane path and of the
/// kernel's own passes. With AVX-512 a lane vector of 32 lanes is 4 zmm registers (16 lanes made
/// the runner's pass latency-bound, no faster per lane). With AVX2 it would be 8 of the 16 ymm
/// registers and the passes spilled: 16 lanes (4 ymm) took `runner_cpu 20 201` from a median of
/// 403 to 277 ns per trial (minimum 326 to 255) on an AMD EPYC Zen 3 host (20 interleaved
/// pairs). Lanes never interact, so results do not depend on it. Each vector path is compiled
/// only for its own width and the tail's (`lane_trial::lane_path_compiled`).
struct RunnerLanes;

impl PerIsa for RunnerLanes {
    const BASELINE: usize = NARROW_LANES;
    const AVX2: usize = NARROW_LANES;
    const AVX512: usize = LANES;
}

/// Lane-major buffers of blocks of `W` lanes: one `[f64; W]` row per sample and channel.
#[derive(Debug, Clone)]
struct Workspace<const W: usize> {
    /// w (or u), N r rows.
    w: Vec<[f64; W]>,
    /// The reference term r, N m rows.
    r: Vec<[f64; W]>,
    /// The computed errors, N m rows.
    e: Vec<[f64; W]>,
    /// State, next state, v, e and u of one sample: (2 n + 2 m + r) rows.
    small: Vec<[f64; W]>,
}

impl<const W: usize> Workspace<W> {
    fn new() -> Self {
        Self {
            w: Vec::new(),
            r: Vec::new(),
            e: Vec::new(),
            small: Vec::new(),
        }
    }

    /// Sizes the buffers for `n_samples` (once per horizon).
    fn reserve(&mut self, k: &Coefficients, n_samples: usize) {
        let (n, m, r) = (k.n, k.m, k.r);
        for (buf, rows) in [
            (&mut self.w, n_samples * r),
            (&mut self.r, n_samples * m),
            (&mut self.e, n_samples * m),
            (&mut self.small, 2 * n + 2 * m + r),
        ] {
            if buf.len() != rows {
                buf.resize(rows, [0.0; W]);
            }
        }
    }
}

/// The arguments of one pass that stay the same for every block of it.
#[derive(Clone, Copy)]
struct Pass<'a> {
    mode: Mode,
    /// Inputs w (N r x J), absent = zero.
    w: Option<MatRef<'a, f64>>,
    /// References r (N m x J), absent = zero.
    r: Option<MatRef<'a, f64>>,
    /// Added to the result when given.
    base: Option<MatRef<'a, f64>>,
}

/// Columns `c0..c0 + width` (`width <= W`) of a pass as one block of `W` lanes: transpose in,
/// recur, transpose out. Compiled once per instruction set (see [`block`]).
#[inline(always)]
fn block_body<const W: usize>(
    k: &Coefficients,
    ws: &mut Workspace<W>,
    pass: Pass<'_>,
    out: MatMut<'_, f64>,
    c0: usize,
    width: usize,
) {
    let n_samples = out.nrows() / k.m;
    ws.reserve(k, n_samples);
    if let Some(w) = pass.w {
        gather(w, c0, width, &mut ws.w);
    }
    if let Some(r) = pass.r {
        gather(r, c0, width, &mut ws.r);
    }
    let lanes = Lanes {
        w: &ws.w,
        r: &ws.r,
        e: &mut ws.e,
        small: &mut ws.small,
    };
    let (has_w, has_r) = (pass.w.is_some(), pass.r.is_some());
    recur_shape(k, pass.mode, has_w, has_r, n_samples, lanes);
    scatter(&ws.e, pass.base, c0, width, out);
}

/// Defines `fn $entry<const W: usize>(isa: Isa, args..)`, which runs the `#[inline(always)]`
/// function `$body` compiled for the instruction set `isa` (detected by [`Isa::detect`]): the
/// one place the vector paths are compiled and chosen, for the kernel's passes and the runner's
/// lane trials alike. With `$body<$per>`, the body takes a second const parameter, the
/// [`PerIsa`] constant of `$per` for the path it is compiled for (a register-blocking width that
/// changes no result, only which registers hold it). With `if $compiled`, a `const fn(Isa,
/// usize) -> bool`, a vector path is compiled for `W` only where `$compiled(isa, W)` holds (the
/// condition is a constant, so the others are never instantiated); the rest run the baseline
/// path, which gives the same bits.
macro_rules! isa_dispatch {
    ($(#[$doc:meta])* fn $entry:ident => $body:ident $(<$per:ty>)? ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:tt)? $(if $compiled:path)?) => {
        $(#[$doc])*
        fn $entry<const W: usize>(isa: Isa, $($arg: $ty),*) $(-> $ret)? {
            /// `$body` compiled with AVX2 and FMA.
            ///
            /// # Safety
            /// The CPU must support both (checked by [`Isa::detect`]).
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<const W: usize>($($arg: $ty),*) $(-> $ret)? {
                $body::<W $(, { <$per as PerIsa>::AVX2 })?>($($arg),*)
            }
            /// `$body` compiled with AVX-512F and FMA.
            ///
            /// # Safety
            /// As for `avx2`.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn avx512<const W: usize>($($arg: $ty),*) $(-> $ret)? {
                $body::<W $(, { <$per as PerIsa>::AVX512 })?>($($arg),*)
            }
            match isa {
                // SAFETY: `Isa::detect` saw the features on this CPU.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 if isa_dispatch!(@compiled Isa::Avx2, W $(, $compiled)?) => unsafe {
                    avx2::<W>($($arg),*)
                },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 if isa_dispatch!(@compiled Isa::Avx512, W $(, $compiled)?) => unsafe {
                    avx512::<W>($($arg),*)
                },
                _ => $body::<W $(, { <$per as PerIsa>::BASELINE })?>($($arg),*),
            }
        }
    };
    (@compiled $isa:expr, $w:ident) => {
        true
    };
    (@compiled $isa:expr, $w:ident, $compiled:path) => {
        const { $compiled($isa, $w) }
    };
}
/// For the runner's lane-path bookkeeping, compiled and chosen the same way.
pub(crate) use isa_dispatch;

isa_dispatch!(
    /// [`block_body`] on the widest instruction set the CPU has.
    fn block => block_body(
        k: &Coefficients,
        ws: &mut Workspace<W>,
        pass: Pass<'_>,
        out: MatMut<'_, f64>,
        c0: usize,
        width: usize,
    ) if lane_trial::lane_path_compiled
);

mod lane_trial;

pub(crate) use lane_trial::{lane_path_compiled, BlockSums, LaneBlock, LaneLaw, LaneSums};

/// The state-space lane kernel (see the module docs). Holds the plant's matrices flattened
/// row-major and lane workspaces; allocation-free after the first call for a horizon.
#[derive(Debug, Clone)]
pub struct StateSpaceLanes {
    k: Coefficients,
    isa: Isa,
    /// Buffers of the full blocks ([`RunnerLanes`] wide: 32 or 16 lanes) and of the tail blocks.
    full: Workspace<LANES>,
    narrow: Workspace<NARROW_LANES>,
    tail: Workspace<TAIL_LANES>,
}

fn flat(m: MatRef<'_, f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)]))
        .collect()
}

/// Rows `rows` and columns `cols` of `m`, flattened row-major (as [`flat`] for all of them).
fn flat_sub(m: MatRef<'_, f64>, rows: &[usize], cols: &[usize]) -> Vec<f64> {
    rows.iter()
        .flat_map(|&i| cols.iter().map(move |&j| m[(i, j)]))
        .collect()
}

/// Column `c` of `x` as a contiguous slice (every matrix the runner passes has unit row stride).
fn column<'a>(x: MatRef<'a, f64>, c: usize) -> &'a [f64] {
    x.col(c)
        .try_as_col_major()
        .expect("kernel inputs have contiguous columns")
        .as_slice()
}

/// Side of the square tiles the transpositions move through registers.
const SQ: usize = 8;

/// Columns `c0..c0 + SQ` of `x`, rows `..rows`, as slices.
#[inline(always)]
fn column_group<'a>(x: MatRef<'a, f64>, c0: usize, rows: usize) -> [&'a [f64]; SQ] {
    std::array::from_fn(|q| &column(x, c0 + q)[..rows])
}

/// Transposes columns `c0..c0 + width` of `x` into lane rows (padded lanes zeroed). Groups of
/// [`SQ`] full columns move as SQ x SQ tiles (contiguous loads and stores, a transpose in
/// registers); a partial group element by element.
#[inline(always)]
fn gather<const W: usize>(x: MatRef<'_, f64>, c0: usize, width: usize, dst: &mut [[f64; W]]) {
    let rows = dst.len();
    debug_assert_eq!(x.nrows(), rows);
    if width < W {
        for row in dst.iter_mut() {
            row[width..].fill(0.0);
        }
    }
    let tiled = rows / SQ * SQ;
    let mut l0 = 0;
    while l0 + SQ <= width {
        let cols = column_group(x, c0 + l0, rows);
        for i0 in (0..tiled).step_by(SQ) {
            let t: [[f64; SQ]; SQ] = std::array::from_fn(|q| {
                let mut v = [0.0; SQ];
                v.copy_from_slice(&cols[q][i0..i0 + SQ]);
                v
            });
            for (k, row) in dst[i0..i0 + SQ].iter_mut().enumerate() {
                let lanes = &mut row[l0..l0 + SQ];
                for q in 0..SQ {
                    lanes[q] = t[q][k];
                }
            }
        }
        for (i, row) in dst.iter_mut().enumerate().skip(tiled) {
            for q in 0..SQ {
                row[l0 + q] = cols[q][i];
            }
        }
        l0 += SQ;
    }
    for l in l0..width {
        for (row, &v) in dst.iter_mut().zip(column(x, c0 + l)) {
            row[l] = v;
        }
    }
}

/// Transposes lane rows back into columns `c0..c0 + width` of `out`, adding `base`
/// (tiles as in [`gather`]).
#[inline(always)]
fn scatter<const W: usize>(
    src: &[[f64; W]],
    base: Option<MatRef<'_, f64>>,
    c0: usize,
    width: usize,
    mut out: MatMut<'_, f64>,
) {
    let rows = src.len();
    let tiled = rows / SQ * SQ;
    let mut l0 = 0;
    while l0 + SQ <= width {
        let mut it = out.as_mut().subcols_mut(c0 + l0, SQ).col_iter_mut();
        let cols: [&mut [f64]; SQ] = std::array::from_fn(|_| {
            let col = it.next().expect("SQ columns");
            &mut col
                .try_as_col_major_mut()
                .expect("kernel outputs have contiguous columns")
                .as_slice_mut()[..rows]
        });
        let bases = base.map(|b| column_group(b, c0 + l0, rows));
        for i0 in (0..tiled).step_by(SQ) {
            let t: [[f64; SQ]; SQ] = std::array::from_fn(|k| {
                let mut v = [0.0; SQ];
                v.copy_from_slice(&src[i0 + k][l0..l0 + SQ]);
                v
            });
            for q in 0..SQ {
                let dst = &mut cols[q][i0..i0 + SQ];
                match &bases {
                    Some(b) => {
                        let b = &b[q][i0..i0 + SQ];
                        for k in 0..SQ {
                            dst[k] = b[k] + t[k][q];
                        }
                    }
                    None => {
                        for k in 0..SQ {
                            dst[k] = t[k][q];
                        }
                    }
                }
            }
        }
        for i in tiled..rows {
            for q in 0..SQ {
                let v = src[i][l0 + q];
                cols[q][i] = match &bases {
                    Some(b) => b[q][i] + v,
                    None => v,
                };
            }
        }
        l0 += SQ;
    }
    for l in l0..width {
        let dst = out
            .as_mut()
            .col_mut(c0 + l)
            .try_as_col_major_mut()
            .expect("kernel outputs have contiguous columns")
            .as_slice_mut();
        match base {
            Some(b) => {
                for ((d, row), bv) in dst.iter_mut().zip(src).zip(column(b, c0 + l)) {
                    *d = bv + row[l];
                }
            }
            None => {
                for (d, row) in dst.iter_mut().zip(src) {
                    *d = row[l];
                }
            }
        }
    }
}

/// `acc[l] + g * x[l]` rounded once (a fused multiply-add) for every lane: the recursion's
/// multiply-adds, one instruction and one rounding each on CPUs with FMA (every instruction set
/// path gives the same bits, fused or not in hardware, since `mul_add` is correctly rounded).
#[inline(always)]
fn fma<const W: usize>(acc: &mut [f64; W], g: f64, x: &[f64; W]) {
    for l in 0..W {
        acc[l] = g.mul_add(x[l], acc[l]);
    }
}

/// `acc[l] - g * x[l]` rounded once, for every lane.
#[inline(always)]
fn fms<const W: usize>(acc: &mut [f64; W], g: f64, x: &[f64; W]) {
    for l in 0..W {
        acc[l] = (-g).mul_add(x[l], acc[l]);
    }
}

/// The lane buffers of one block, viewed as rows of `W` lanes.
struct Lanes<'a, const W: usize> {
    w: &'a [[f64; W]],
    r: &'a [[f64; W]],
    e: &'a mut [[f64; W]],
    small: &'a mut [[f64; W]],
}

/// The per-sample rows of one lane block's recursion: state, next state, v = r - C x - D w,
/// the error and the plant input.
struct StepRows<'a, const W: usize> {
    x: &'a mut [[f64; W]],
    x_next: &'a mut [[f64; W]],
    v: &'a mut [[f64; W]],
    /// e(i) after [`step`].
    ev: &'a mut [[f64; W]],
    u: &'a mut [[f64; W]],
}

impl<'a, const W: usize> StepRows<'a, W> {
    /// Splits `small` (at least 2 n + 2 m + r rows) into the step's rows.
    #[inline(always)]
    fn split<S: Shape>(sh: S, small: &'a mut [[f64; W]]) -> Self {
        let (x, rest) = small.split_at_mut(sh.n());
        let (x_next, rest) = rest.split_at_mut(sh.n());
        let (v, rest) = rest.split_at_mut(sh.m());
        let (ev, rest) = rest.split_at_mut(sh.m());
        let u = &mut rest[..sh.r()];
        Self {
            x,
            x_next,
            v,
            ev,
            u,
        }
    }
}

/// One sample of the recursion for every lane: from w(i) (`wi`, used if `has_w`) and r(i)
/// (`ri`, used if `has_r`) writes e(i) into `rows.ev` and advances the state `rows.x`.
/// The one place the closed loop's per-sample arithmetic is written (the kernel's passes and
/// the runner's fused lane trials both call it).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn step<S: Shape, const W: usize>(
    sh: S,
    k: &StepCoefficients<'_>,
    mode: Mode,
    has_w: bool,
    has_r: bool,
    wi: &[[f64; W]],
    ri: &[[f64; W]],
    rows: &mut StepRows<'_, W>,
) {
    let zero = [0.0; W];
    let (n, m, ni) = (sh.n(), sh.m(), sh.r());
    let (a, b, c, d) = (&k.a[..n * n], &k.b[..n * ni], &k.c[..m * n], &k.d[..m * ni]);
    let (k2, m0_inv) = (&k.k2[..ni * m], &k.m0_inv[..m * m]);
    let wi = if has_w { &wi[..ni] } else { &[] };
    let StepRows {
        x,
        x_next,
        v,
        ev,
        u,
    } = rows;
    // v = r - C x - D w.
    for aa in 0..m {
        let mut acc = if has_r { ri[aa] } else { zero };
        for s in 0..n {
            fms(&mut acc, c[aa * n + s], &x[s]);
        }
        for (kk, wk) in wi.iter().enumerate() {
            fms(&mut acc, d[aa * ni + kk], wk);
        }
        v[aa] = acc;
    }
    match mode {
        Mode::Open => {
            ev.copy_from_slice(v);
            if has_w {
                u.copy_from_slice(wi);
            } else {
                u.fill(zero);
            }
        }
        Mode::Closed => {
            // e = (I + D K2)^-1 v, u = w + K2 e.
            for aa in 0..m {
                let mut acc = zero;
                for bb in 0..m {
                    fma(&mut acc, m0_inv[aa * m + bb], &v[bb]);
                }
                ev[aa] = acc;
            }
            for kk in 0..ni {
                let mut acc = if has_w { wi[kk] } else { zero };
                for aa in 0..m {
                    fma(&mut acc, k2[kk * m + aa], &ev[aa]);
                }
                u[kk] = acc;
            }
        }
    }
    // x <- A x + B u.
    for s in 0..n {
        let mut acc = zero;
        for t in 0..n {
            fma(&mut acc, a[s * n + t], &x[t]);
        }
        for kk in 0..ni {
            fma(&mut acc, b[s * ni + kk], &u[kk]);
        }
        x_next[s] = acc;
    }
    x.copy_from_slice(x_next);
}

/// One recursion pass over `n_samples` samples of one lane block: reads `w` (if `has_w`) and
/// `r` (if `has_r`), writes `e`. The state starts at zero.
#[inline(always)]
fn recur<S: Shape, const W: usize>(
    sh: S,
    k: &Coefficients,
    mode: Mode,
    has_w: bool,
    has_r: bool,
    n_samples: usize,
    lanes: Lanes<'_, W>,
) {
    let (m, ni) = (sh.m(), sh.r());
    let mut buf = [0.0; LOCAL_COEFFICIENTS];
    let k = k.local(sh, &mut buf);
    let mut rows = StepRows::split(sh, lanes.small);
    rows.x.fill([0.0; W]);
    let w_all = &lanes.w[..if has_w { n_samples * ni } else { 0 }];
    let r_all = &lanes.r[..if has_r { n_samples * m } else { 0 }];
    let e_all = &mut lanes.e[..n_samples * m];
    for i in 0..n_samples {
        let wi = if has_w {
            &w_all[i * ni..(i + 1) * ni]
        } else {
            &[]
        };
        let ri = if has_r {
            &r_all[i * m..(i + 1) * m]
        } else {
            &[]
        };
        step(sh, &k, mode, has_w, has_r, wi, ri, &mut rows);
        e_all[i * m..(i + 1) * m].copy_from_slice(rows.ev);
    }
}

/// Dispatches to a monomorphised recursion for the common small shapes.
#[inline(always)]
fn recur_shape<const W: usize>(
    k: &Coefficients,
    mode: Mode,
    has_w: bool,
    has_r: bool,
    n_samples: usize,
    lanes: Lanes<'_, W>,
) {
    macro_rules! fixed {
        ($($n:literal, $m:literal, $r:literal);*) => {
            match (k.n, k.m, k.r) {
                $(($n, $m, $r) => {
                    // The per-sample state on the stack: with every index a constant after
                    // unrolling, it lives in registers.
                    let mut small = [[0.0; W]; 2 * $n + 2 * $m + $r];
                    let lanes = Lanes { small: &mut small, ..lanes };
                    recur(Fixed::<$n, $m, $r>, k, mode, has_w, has_r, n_samples, lanes)
                })*
                (n, m, r) => recur(Dynamic { n, m, r }, k, mode, has_w, has_r, n_samples, lanes),
            }
        };
    }
    fixed!(1, 1, 1; 2, 1, 1; 3, 1, 1; 4, 1, 1; 2, 2, 2; 3, 2, 2; 4, 2, 2)
}

impl StateSpaceLanes {
    /// Jobs per full block of the runner's lane path on this CPU ([`RunnerLanes`]: [`LANES`] or
    /// [`NARROW_LANES`]).
    pub(crate) fn runner_lanes(&self) -> usize {
        self.isa.select::<RunnerLanes>()
    }

    /// The instruction set this kernel runs on (detected once, when it was made), for code that
    /// runs beside it in the same vector paths (the runner's lane-path bookkeeping).
    pub(crate) fn isa(&self) -> Isa {
        self.isa
    }

    /// A kernel for `op`'s plant and K2 (reads only the plant, K2 and (I + D K2)^-1: no lifted matrix).
    ///
    /// The recursion runs on the plant's [`structural_states`](crate::structural_states) only
    /// (E3: one of its two states), which gives the same finite results to the bit for fewer
    /// operations: the free response of x0 is not part of these recursions (it is in r).
    ///
    /// # Panics
    /// When `op` has no state-space model (built by [`Operator::from_markov`]); use
    /// [`StateSpaceLanes::try_new`] where that can happen.
    pub fn new(op: &Operator) -> Self {
        Self::try_new(op)
            .expect("the state-space kernel needs an operator with a state-space model")
    }

    /// [`StateSpaceLanes::new`], or `None` when `op` has no state-space model.
    pub fn try_new(op: &Operator) -> Option<Self> {
        let p = op.plant()?;
        let keep = p.structural_states();
        let inputs: Vec<usize> = (0..p.n_inputs()).collect();
        let outputs: Vec<usize> = (0..p.n_outputs()).collect();
        Some(Self {
            k: Coefficients {
                n: keep.len(),
                m: p.n_outputs(),
                r: p.n_inputs(),
                a: flat_sub(p.a(), &keep, &keep),
                b: flat_sub(p.b(), &keep, &inputs),
                c: flat_sub(p.c(), &outputs, &keep),
                d: flat(p.d()),
                k2: flat(op.k2()),
                m0_inv: flat(op.feedthrough_inv()),
            },
            isa: Isa::detect(),
            full: Workspace::new(),
            narrow: Workspace::new(),
            tail: Workspace::new(),
        })
    }

    /// One pass over the samples for every column: the recursion of the module docs with
    /// inputs `w` (N r x J, absent = zero) and references `r` (N m x J, absent = zero);
    /// `base` is added to the result when given. Full blocks of [`RunnerLanes`] jobs (32 with
    /// AVX-512, 16 otherwise), then blocks of [`TAIL_LANES`]; a lane's arithmetic is the same in
    /// every one.
    fn run(
        &mut self,
        mode: Mode,
        w: Option<MatRef<'_, f64>>,
        r: Option<MatRef<'_, f64>>,
        base: Option<MatRef<'_, f64>>,
        mut out: MatMut<'_, f64>,
    ) {
        let wide = self.runner_lanes() == LANES;
        let (k, isa) = (&self.k, self.isa);
        let pass = Pass { mode, w, r, base };
        let j = out.ncols();
        let mut c0 = if wide {
            full_blocks(isa, k, &mut self.full, pass, out.as_mut())
        } else {
            full_blocks(isa, k, &mut self.narrow, pass, out.as_mut())
        };
        while c0 < j {
            let width = TAIL_LANES.min(j - c0);
            block(isa, k, &mut self.tail, pass, out.as_mut(), c0, width);
            c0 += width;
        }
    }
}

/// The leading full blocks of `W` columns of a pass, in `ws`; returns the columns they took.
fn full_blocks<const W: usize>(
    isa: Isa,
    k: &Coefficients,
    ws: &mut Workspace<W>,
    pass: Pass<'_>,
    mut out: MatMut<'_, f64>,
) -> usize {
    let j = out.ncols();
    let mut c0 = 0;
    while j - c0 >= W {
        block(isa, k, ws, pass, out.as_mut(), c0, W);
        c0 += W;
    }
    c0
}

impl TrialKernel for StateSpaceLanes {
    fn name(&self) -> &'static str {
        NAME
    }

    fn lanes(&self) -> Option<&StateSpaceLanes> {
        Some(self)
    }

    fn prefers_stacked(&self) -> bool {
        true
    }

    fn open_loop(
        &mut self,
        _op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.run(Mode::Open, Some(u), Some(r), None, e);
    }

    fn apply_s(&mut self, _op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, _par: Par) {
        self.run(Mode::Closed, None, Some(r), None, out);
    }

    fn closed_loop(
        &mut self,
        _op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.run(Mode::Closed, Some(w), None, Some(sr), e);
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        let nr = op.n_samples() * op.n_inputs();
        let (w, r) = wr.split_at_row(nr);
        self.run(Mode::Closed, Some(w), Some(r), None, e);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::Lead;
    use crate::plant::DiscretePlant;
    use faer::Mat;

    /// A deterministic pseudo-random value in [-0.5, 0.5) from a counter.
    fn noise(i: usize) -> f64 {
        let x = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        ((x >> 11) as f64 / (1u64 << 53) as f64) - 0.5
    }

    fn plant(n: usize, m: usize, r: usize) -> DiscretePlant {
        let mut k = 0;
        let mut next = |scale: f64| {
            k += 1;
            scale * noise(k)
        };
        let a = Mat::from_fn(n, n, |i, j| if i == j { 0.5 } else { 0.0 } + next(0.4));
        let b = Mat::from_fn(n, r, |_, _| next(1.0));
        let c = Mat::from_fn(m, n, |_, _| next(1.0));
        let d = Mat::from_fn(m, r, |i, j| if i == j { 1.0 } else { 0.0 } + next(0.2));
        DiscretePlant::new(a, b, c, d, 0.01).unwrap()
    }

    /// Every instruction-set path this CPU can run, the baseline first.
    fn isa_paths() -> Vec<Isa> {
        let mut paths = vec![Isa::Baseline];
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::arch::is_x86_feature_detected!("fma");
            if fma && std::arch::is_x86_feature_detected!("avx2") {
                paths.push(Isa::Avx2);
            }
            if fma && std::arch::is_x86_feature_detected!("avx512f") {
                paths.push(Isa::Avx512);
            }
        }
        paths
    }

    /// Bits of a lane block of `W` lanes through trial 1 and closed-loop trials with every
    /// learning switch, on instruction-set path `isa`: errors, inputs and every lane's norm sums.
    fn lane_bits<const W: usize>(op: &Operator, isa: Isa, lam: usize) -> Vec<u64> {
        let (n_samples, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
        let mut k = StateSpaceLanes::new(op);
        k.isa = isa;
        let mut blk = LaneBlock::<W>::new(n_samples, m, r);
        let mut c = 0;
        let mut next = |scale: f64| {
            c += 1;
            scale * noise(9_000_000 + c)
        };
        for row in blk.r.iter_mut().chain(blk.u.iter_mut()) {
            row.iter_mut().for_each(|x| *x = next(1.0));
        }
        for row in blk.k1.iter_mut().chain(&mut blk.ld1).chain(&mut blk.kd) {
            row.iter_mut().for_each(|x| *x = next(0.3));
        }
        let mut seen = Vec::new();
        let mut record = |blk: &LaneBlock<W>| {
            for row in blk.e_new.iter().chain(&blk.u) {
                seen.extend(row.iter().map(|x| x.to_bits()));
            }
            for l in 0..W {
                let s = blk.sums(l, true, lam);
                seen.extend([s.l1, s.l2, s.sup, blk.uncontrollable_sup(l)].map(f64::to_bits));
            }
        };
        k.lane_first(&mut blk, lam);
        record(&blk);
        for (use_prev, prev_is_cur, has_kd) in [
            (true, true, false),
            (true, false, true),
            (false, false, false),
        ] {
            let law = LaneLaw {
                lam,
                use_prev,
                prev_is_cur,
                has_kd,
            };
            k.lane_next(&mut blk, law);
            record(&blk);
        }
        seen
    }

    /// The runner's lane trials on every instruction-set path this CPU has, in blocks of every
    /// width the runner uses ([`LANES`], [`NARROW_LANES`], [`TAIL_LANES`]): bit-identical to the
    /// baseline path, for monomorphised and run-time shapes.
    #[test]
    fn lane_trials_give_the_same_bits_on_every_isa_path() {
        let paths = isa_paths();
        for (n, m, r, lam) in [(2, 1, 1, 0), (3, 2, 2, 1), (5, 1, 1, 2), (3, 2, 1, 0)] {
            let p = plant(n, m, r);
            let k2 = Mat::from_fn(r, m, |i, j| 0.1 + 0.05 * noise(i * 7 + j));
            let op = Operator::new_structured(&p, 29, Lead::Fixed(lam), &k2).unwrap();
            let want = [
                lane_bits::<LANES>(&op, Isa::Baseline, lam),
                lane_bits::<NARROW_LANES>(&op, Isa::Baseline, lam),
                lane_bits::<TAIL_LANES>(&op, Isa::Baseline, lam),
            ];
            for w in &want {
                assert!(w.iter().any(|&b| f64::from_bits(b).abs() > 1e-3));
            }
            for &isa in &paths[1..] {
                let got = [
                    lane_bits::<LANES>(&op, isa, lam),
                    lane_bits::<NARROW_LANES>(&op, isa, lam),
                    lane_bits::<TAIL_LANES>(&op, isa, lam),
                ];
                // The runner's full and tail widths are compiled for every vector path; the
                // other widths run the baseline path there (nothing to compare).
                assert!(lane_trial::lane_path_compiled(
                    isa,
                    isa.select::<RunnerLanes>()
                ));
                assert!(lane_trial::lane_path_compiled(isa, TAIL_LANES));
                let widths = [LANES, NARROW_LANES, TAIL_LANES];
                for (w, (g, want)) in widths.iter().zip(got.iter().zip(&want)) {
                    if lane_trial::lane_path_compiled(isa, *w) {
                        assert_eq!(
                            g, want,
                            "{isa:?}, {w} lanes, shape ({n}, {m}, {r}), lead {lam}"
                        );
                    }
                }
            }
        }
    }

    /// Every instruction-set path this CPU has, every monomorphised shape and the run-time
    /// fallback, full and tail blocks: bit-identical to the baseline path.
    #[test]
    fn every_isa_path_gives_the_same_bits() {
        let paths = isa_paths();
        eprintln!("instruction-set paths on this CPU: {paths:?}");
        let jobs = LANES + TAIL_LANES + 3;
        for (n, m, r) in [
            (2, 1, 1),
            (4, 1, 1),
            (3, 2, 2),
            (5, 1, 1),
            (3, 2, 1),
            (6, 3, 3),
        ] {
            let p = plant(n, m, r);
            let n_samples = 37;
            let k2 = Mat::from_fn(r, m, |i, j| 0.1 + 0.05 * noise(i * 7 + j));
            let op = Operator::new_structured(&p, n_samples, Lead::Fixed(0), &k2).unwrap();
            let w = Mat::from_fn(n_samples * r, jobs, |i, j| noise(i * 1000 + j));
            let rr = Mat::from_fn(n_samples * m, jobs, |i, j| noise(7_000_000 + i * 1000 + j));
            let mut want = Mat::<f64>::zeros(n_samples * m, jobs);
            let mut kernel = StateSpaceLanes::new(&op);
            kernel.isa = Isa::Baseline;
            let mut wr = Mat::<f64>::zeros(n_samples * (r + m), jobs);
            wr.as_mut().subrows_mut(0, n_samples * r).copy_from(&w);
            wr.as_mut()
                .subrows_mut(n_samples * r, n_samples * m)
                .copy_from(&rr);
            kernel.closed_loop_stacked(&op, wr.as_ref(), want.as_mut(), Par::Seq);
            assert!(want.norm_max() > 0.0 && want.norm_max().is_finite());
            for &isa in &paths[1..] {
                let mut k = StateSpaceLanes::new(&op);
                k.isa = isa;
                let mut got = Mat::<f64>::zeros(n_samples * m, jobs);
                k.closed_loop_stacked(&op, wr.as_ref(), got.as_mut(), Par::Seq);
                for j in 0..jobs {
                    for i in 0..n_samples * m {
                        assert_eq!(
                            got[(i, j)].to_bits(),
                            want[(i, j)].to_bits(),
                            "{isa:?}, shape ({n}, {m}, {r}), row {i}, job {j}"
                        );
                    }
                }
            }
        }
    }
}
