//! The trial-kernel seam: "advance a batch of jobs one trial".
//!
//! Columns of every matrix are jobs. A kernel computes the closed-loop trial error
//! `e = S r - T w` (S = (I + G K2)^-1, T = S G) from the pre-feedback input w of each
//! job, and the open-loop first trial `e = r - G u`. The dense lifted GEMM kernel is the
//! reference; the state-space lane kernel ([`StateSpaceLanes`]) and the FFT convolution
//! kernel ([`FftConvolution`]) implement the same trait and are tested against it.
//!
//! Every kernel computes each column (job) with arithmetic that does not depend on how many
//! other columns share the call or where the column sits: the dense kernel runs its GEMMs on
//! fixed-width, zero-padded column blocks ([`DENSE_BLOCK`]), the lane kernel pads its last lane
//! group, and the FFT kernel transforms one column at a time. Results are therefore bit-identical
//! whatever the batch composition (thread count, shard split).

mod cost;
mod fft;
mod state_space;

pub use cost::{choose_kernel, state_space_flops, KernelCost, DENSE_MEMORY_LIMIT};
pub use fft::{FftConvolution, DIRECT_BELOW};
pub(crate) use state_space::{
    isa_dispatch, lane_path_compiled, BlockSums, Isa, LaneBlock, LaneLaw, LaneSums, NARROW_LANES,
};
pub use state_space::{StateSpaceLanes, LANES, TAIL_LANES};

use crate::operator::Operator;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};

/// A trial kernel. All methods overwrite `e`/`out` and must not allocate per call (workspaces
/// are sized on first use).
pub trait TrialKernel {
    /// Stable name reported in every job outcome.
    fn name(&self) -> &'static str;

    /// Open-loop trial (trial 1): `e = r - G u`. `u` is N r x J, `r` and `e` N m x J.
    fn open_loop(
        &mut self,
        op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    );

    /// `out = S r` for a reference term that stays constant over the trials of a job.
    fn apply_s(&mut self, op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, par: Par);

    /// Closed-loop trial with a constant reference term: `e = sr - T w` (`sr` from [`Self::apply_s`]).
    fn closed_loop(
        &mut self,
        op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    );

    /// Closed-loop trial with a reference term that changes per trial (perturbed x0, noise):
    /// `wr` stacks `[w; r]` ((N r + N m) x J) and `e = S r - T w`.
    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    );

    /// Whether deterministic jobs should also run the stacked pass (`e = S r - T w` from
    /// `[w; r]`) rather than `sr - T w`: true for the state-space kernel, whose recursion reads
    /// r as cheaply as S r and then gives its lane path's arithmetic (the same bits).
    fn prefers_stacked(&self) -> bool {
        false
    }

    /// The state-space lane kernel behind this kernel, if it is one. The runner then keeps
    /// deterministic jobs in lanes for all their trials, which gives the same bits as the
    /// passes above with less work.
    fn lanes(&self) -> Option<&StateSpaceLanes> {
        None
    }
}

/// A kernel used only through its trial passes: the runner never takes the lane path with it
/// (`lanes` is `None`), so it runs the job-major path. For comparisons of the two paths (tests,
/// benchmarks); the results are the same bits.
#[derive(Debug, Clone)]
pub struct PassesOnly<K>(pub K);

impl<K: TrialKernel> TrialKernel for PassesOnly<K> {
    fn name(&self) -> &'static str {
        self.0.name()
    }

    fn open_loop(
        &mut self,
        op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    ) {
        self.0.open_loop(op, u, r, e, par)
    }

    fn apply_s(&mut self, op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, par: Par) {
        self.0.apply_s(op, r, out, par)
    }

    fn closed_loop(
        &mut self,
        op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    ) {
        self.0.closed_loop(op, w, sr, e, par)
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    ) {
        self.0.closed_loop_stacked(op, wr, e, par)
    }

    fn prefers_stacked(&self) -> bool {
        self.0.prefers_stacked()
    }
}

/// The built-in kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Kernel {
    /// Dense lifted operators, one GEMM per block of jobs per trial ([`DenseLifted`]).
    #[default]
    DenseLifted,
    /// Time-domain recursion of the closed loop, jobs in SIMD lanes ([`StateSpaceLanes`]).
    StateSpace,
    /// Causal convolutions with the closed loop's Markov sequences by real FFT ([`FftConvolution`]).
    Fft,
}

impl Kernel {
    /// Stable name of the kernel (the jobs table's `kernel` column).
    pub fn name(&self) -> &'static str {
        match self {
            Kernel::DenseLifted => DENSE_NAME,
            Kernel::StateSpace => state_space::NAME,
            Kernel::Fft => fft::NAME,
        }
    }

    /// Whether this kernel reads the dense N x N operators (G, T, S) of an [`Operator`].
    pub fn needs_dense(&self) -> bool {
        matches!(self, Kernel::DenseLifted)
    }

    /// A fresh kernel instance (with empty workspaces) for `op`. `StateSpace` on an operator
    /// without a state-space model ([`Operator::from_markov`]) gives the FFT kernel.
    pub fn instantiate(&self, op: &Operator) -> Box<dyn TrialKernel + Send> {
        match self {
            Kernel::DenseLifted => Box::new(DenseLifted::default()),
            Kernel::StateSpace => match StateSpaceLanes::try_new(op) {
                Some(k) => Box::new(k),
                // No state-space model (Markov parameters only): the FFT kernel reads only
                // the Markov blocks, and its name is what the jobs table records.
                None => Box::new(FftConvolution::new(op)),
            },
            Kernel::Fft => Box::new(FftConvolution::new(op)),
        }
    }
}

const DENSE_NAME: &str = "dense-lifted";

/// Column-block width of the dense kernel's GEMMs. Every GEMM has exactly this many columns
/// (the last block is zero-padded), so a job's arithmetic does not depend on the batch width.
pub const DENSE_BLOCK: usize = 8;

/// The reference kernel: dense lifted matrices and one faer GEMM per block of
/// [`DENSE_BLOCK`] jobs per trial.
///
/// faer's GEMM blocks its loops by the matrix shape, so a column's result in a product with
/// J columns can differ in the last bits from the same column's result with J' columns. To
/// make a job's numbers independent of its neighbours, every product runs on a contiguous,
/// zero-padded workspace of exactly [`DENSE_BLOCK`] columns.
#[derive(Debug, Clone)]
pub struct DenseLifted {
    rhs: Mat<f64>,
    prod: Mat<f64>,
}

impl Default for DenseLifted {
    fn default() -> Self {
        Self::new()
    }
}

impl DenseLifted {
    /// A kernel with empty workspaces.
    pub fn new() -> Self {
        Self {
            rhs: Mat::new(),
            prod: Mat::new(),
        }
    }

    /// For each block of columns: `prod = a x[:, block]` (zero-padded to [`DENSE_BLOCK`]
    /// columns), then `finish(column, prod column)` writes the block's outputs.
    fn blocked(
        &mut self,
        a: MatRef<'_, f64>,
        x: MatRef<'_, f64>,
        mut finish: impl FnMut(usize, &[f64]),
    ) {
        let (k, j) = (x.nrows(), x.ncols());
        if self.rhs.nrows() != k || self.rhs.ncols() != DENSE_BLOCK {
            self.rhs = Mat::zeros(k, DENSE_BLOCK);
        }
        if self.prod.nrows() != a.nrows() || self.prod.ncols() != DENSE_BLOCK {
            self.prod = Mat::zeros(a.nrows(), DENSE_BLOCK);
        }
        let mut c0 = 0;
        while c0 < j {
            let width = DENSE_BLOCK.min(j - c0);
            for c in 0..DENSE_BLOCK {
                let dst = self
                    .rhs
                    .col_mut(c)
                    .try_as_col_major_mut()
                    .expect("contiguous");
                let dst = dst.as_slice_mut();
                if c < width {
                    for (i, d) in dst.iter_mut().enumerate() {
                        *d = x[(i, c0 + c)];
                    }
                } else {
                    dst.fill(0.0);
                }
            }
            matmul(
                self.prod.as_mut(),
                Accum::Replace,
                a,
                self.rhs.as_ref(),
                1.0,
                Par::Seq,
            );
            for c in 0..width {
                finish(c0 + c, self.prod.col_as_slice(c));
            }
            c0 += width;
        }
    }
}

/// `e[:, c] = base[:, c] - p` (or `-p` without a base).
fn write_difference(mut e: MatMut<'_, f64>, base: Option<MatRef<'_, f64>>, c: usize, p: &[f64]) {
    for (i, &pi) in p.iter().enumerate() {
        e[(i, c)] = match base {
            Some(b) => b[(i, c)] - pi,
            None => -pi,
        };
    }
}

impl TrialKernel for DenseLifted {
    fn name(&self) -> &'static str {
        DENSE_NAME
    }

    fn open_loop(
        &mut self,
        op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        mut e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.blocked(op.g(), u, |c, p| {
            write_difference(e.as_mut(), Some(r), c, p)
        });
    }

    fn apply_s(&mut self, op: &Operator, r: MatRef<'_, f64>, mut out: MatMut<'_, f64>, _par: Par) {
        let nr = op.n_samples() * op.n_inputs();
        let neg_s = op
            .closed_loop_stacked()
            .subcols(nr, op.n_samples() * op.n_outputs());
        // out = S r = -((-S) r).
        self.blocked(neg_s, r, |c, p| write_difference(out.as_mut(), None, c, p));
    }

    fn closed_loop(
        &mut self,
        op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        mut e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.blocked(op.t(), w, |c, p| {
            write_difference(e.as_mut(), Some(sr), c, p)
        });
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        mut e: MatMut<'_, f64>,
        _par: Par,
    ) {
        // [T | -S] [w; r] = T w - S r, so e = -(that).
        self.blocked(op.closed_loop_stacked(), wr, |c, p| {
            write_difference(e.as_mut(), None, c, p)
        });
    }
}
