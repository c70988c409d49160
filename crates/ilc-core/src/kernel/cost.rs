//! The cost model that picks a kernel per operator.
//!
//! Estimated time per trial and job, from operation counts and per-kernel throughputs
//! measured by `cargo bench -p ilc-core --bench kernels` on the development machine
//! (benches/README.md, "Kernel cost vs N"):
//!
//! - dense lifted: one N m x N r block of a GEMM, `2 N^2 m r` flops at [`DENSE_FLOPS_PER_NS`];
//! - state space: `2 N (n^2 + n r + n m + m^2 + 2 m r)` flops at [`STATE_SPACE_FLOPS_PER_NS`]
//!   (only when a state-space model exists);
//! - FFT: `(r + m)` real transform pairs of length L = 2N (next power of two) plus `m r`
//!   spectral products, `~ (r + m) 5 L log2 L + 8 m r L` flops at [`FFT_FLOPS_PER_NS`].
//!
//! The cheapest estimate wins; the dense kernel is not chosen when its lifted matrices would
//! exceed [`DENSE_MEMORY_LIMIT`] bytes. Ties go to the dense (reference) kernel.

use super::Kernel;

/// Sustained GEMM throughput of the dense kernel (flops per ns, one thread).
pub const DENSE_FLOPS_PER_NS: f64 = 32.0;
/// Throughput of the state-space lane recursion (flops per ns, one thread).
pub const STATE_SPACE_FLOPS_PER_NS: f64 = 12.0;
/// Throughput of the FFT kernel (flops per ns, one thread).
pub const FFT_FLOPS_PER_NS: f64 = 8.0;
/// Largest memory of the lifted matrices (G and [T | -S]) for which the dense kernel is a candidate.
pub const DENSE_MEMORY_LIMIT: usize = 256 << 20;

/// Estimated ns per trial and job of each kernel for one operator's shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelCost {
    /// Dense lifted kernel (`f64::INFINITY` when its matrices exceed [`DENSE_MEMORY_LIMIT`]).
    pub dense: f64,
    /// State-space lanes (`None` without a state-space model).
    pub state_space: Option<f64>,
    /// FFT convolution.
    pub fft: f64,
}

impl KernelCost {
    /// Estimates for N samples, m outputs, r inputs and `n_states` (`None`: only Markov
    /// parameters are known). Pass the structural order ([`crate::structural_states`]): the
    /// state-space kernel's recursion runs on those states only.
    pub fn estimate(n_samples: usize, n_states: Option<usize>, m: usize, r: usize) -> Self {
        let (nf, mf, rf) = (n_samples as f64, m as f64, r as f64);
        let dense_bytes = (n_samples * m)
            .saturating_mul(n_samples * (2 * r + m))
            .saturating_mul(8);
        let dense = if dense_bytes > DENSE_MEMORY_LIMIT {
            f64::INFINITY
        } else {
            2.0 * nf * nf * mf * rf / DENSE_FLOPS_PER_NS
        };
        let state_space =
            n_states.map(|n| state_space_flops(n_samples, n, m, r) / STATE_SPACE_FLOPS_PER_NS);
        let len = (2 * n_samples).next_power_of_two().max(2) as f64;
        let fft = ((rf + mf) * 5.0 * len * len.log2() + 8.0 * mf * rf * len) / FFT_FLOPS_PER_NS;
        Self {
            dense,
            state_space,
            fft,
        }
    }

    /// The kernel with the smallest estimate (dense on ties).
    pub fn cheapest(&self) -> Kernel {
        let mut best = (Kernel::DenseLifted, self.dense);
        if let Some(ss) = self.state_space {
            if ss < best.1 {
                best = (Kernel::StateSpace, ss);
            }
        }
        if self.fft < best.1 {
            best = (Kernel::Fft, self.fft);
        }
        best.0
    }
}

/// Flops of one trial of the state-space recursion for N samples, `n_states` states, m outputs
/// and r inputs: `2 N (n^2 + n r + n m + m^2 + 2 m r)` (the module docs' count).
pub fn state_space_flops(n_samples: usize, n_states: usize, m: usize, r: usize) -> f64 {
    let (nf, nn, mf, rf) = (n_samples as f64, n_states as f64, m as f64, r as f64);
    2.0 * nf * (nn * nn + nn * (rf + mf) + mf * mf + 2.0 * mf * rf)
}

/// The kernel the cost model picks for an operator of this shape ([`KernelCost::cheapest`]).
pub fn choose_kernel(n_samples: usize, n_states: Option<usize>, m: usize, r: usize) -> Kernel {
    KernelCost::estimate(n_samples, n_states, m, r).cheapest()
}
