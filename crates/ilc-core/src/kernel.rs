//! The trial-kernel seam: "advance a batch of jobs one trial".
//!
//! Columns of every matrix are jobs. A kernel computes the closed-loop trial error
//! `e = S r - T w` (S = (I + G K2)^-1, T = S G) from the pre-feedback input w of each
//! job, and the open-loop first trial `e = r - G u`. The dense lifted GEMM kernel is the
//! reference; faster kernels (state-space lanes, FFT Toeplitz products) implement the same
//! trait and are tested against it.

use crate::operator::Operator;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// A trial kernel. All methods overwrite `e`/`out` and must not allocate per call.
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
}

/// The built-in kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Kernel {
    /// Dense lifted operators, one GEMM per trial ([`DenseLifted`]).
    #[default]
    DenseLifted,
}

impl Kernel {
    /// Stable name of the kernel.
    pub fn name(&self) -> &'static str {
        match self {
            Kernel::DenseLifted => DenseLifted.name(),
        }
    }
}

/// The reference kernel: dense lifted matrices and one faer GEMM per trial.
#[derive(Debug, Clone, Copy, Default)]
pub struct DenseLifted;

impl TrialKernel for DenseLifted {
    fn name(&self) -> &'static str {
        "dense-lifted"
    }

    fn open_loop(
        &mut self,
        op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        mut e: MatMut<'_, f64>,
        par: Par,
    ) {
        e.copy_from(r);
        matmul(e, Accum::Add, op.g(), u, -1.0, par);
    }

    fn apply_s(&mut self, op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, par: Par) {
        let nr = op.n_samples() * op.n_inputs();
        let neg_s = op
            .closed_loop_stacked()
            .subcols(nr, op.n_samples() * op.n_outputs());
        matmul(out, Accum::Replace, neg_s, r, -1.0, par);
    }

    fn closed_loop(
        &mut self,
        op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        mut e: MatMut<'_, f64>,
        par: Par,
    ) {
        e.copy_from(sr);
        matmul(e, Accum::Add, op.t(), w, -1.0, par);
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        par: Par,
    ) {
        // [T | -S] [w; r] = T w - S r, so e = -(that).
        matmul(e, Accum::Replace, op.closed_loop_stacked(), wr, -1.0, par);
    }
}
