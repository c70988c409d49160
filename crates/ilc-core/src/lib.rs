//! ilc-core: the numeric heart of ilc-sweep.
//!
//! Plants (continuous/discrete state space, SISO transfer functions), zero-order hold
//! through a Padé scaling-and-squaring matrix exponential, Markov parameters and the
//! lifted (block lower-triangular Toeplitz) plant, closed-loop operators with
//! current-trial feedback, the learning laws in normalised form, signal norms,
//! convergence bounds, the exact spectral radius of the trial recursion, an independent
//! time-domain simulator, and the one-job runner with its batched (one GEMM per trial)
//! form behind an explicit kernel seam. No I/O, no threads.
//!
//! # Conventions (where ilc-math.md leaves a choice)
//!
//! - **Signals** are N x m matrices (row = sample) at the API; lifted vectors inside are
//!   sample-major (entry `i m + j` = channel j at sample i). N = round(T/dt) + 1
//!   ([`samples_for_horizon`]).
//! - **Trials**: trial 1 runs the initial input open loop (e_1 is the same for every law);
//!   trials k+1 >= 2 use the normalised law with current-trial feedback, solved exactly
//!   through T = (I + G K2)^-1 G. e_0 is [`E0Convention::RepeatFirst`] (e_0 := e_1) by default.
//! - **Lead** lam: the learning terms read e(i + lam) (zero past the horizon); the current-trial
//!   feedback K2 e_{k+1}(i) is never shifted. [`Lead::Auto`] uses the relative degree found in
//!   the Markov parameters ([`markov::RELATIVE_DEGREE_TOL`]).
//! - **PD-type**: Lp = Lp1, Ld = Ld1, derivative = backward difference of the shifted error,
//!   (e(i+lam) - e(i+lam-1)) / dt with e(-1) := 0; see [`Law::PdType`].
//! - **Ill-posed** current-trial loop: ||(I + D K2)^-1|| (1 + ||D K2||) above
//!   [`operator::FEEDTHROUGH_CONDITION_LIMIT`] = 1e12 is [`CoreError::SingularFeedthrough`].
//! - **Bounds** ([`Bounds`]): Theorem 1 for lam = 0 with the valid MIMO lower bound
//!   1/||(I + D K2)^-1||; for lam > 0 the same construction on the controllable samples
//!   (Markov blocks shifted by lam), exact when the error on the first lam samples is zero.
//!   The runner's theorem check uses controllable-sample norms, a relative slack of 1e-9 and an
//!   absolute rounding floor of 8 N eps times the largest norm seen ([`RatioCheck`]).
//! - **Perturbations** ([`Perturbation`]): x0 is redrawn every trial around the nominal x0;
//!   measurement noise enters the error the law and the feedback see, the reported norms are of
//!   the true error yd - y. Each job draws from its own [`SplitMix64`]-based [`Gaussian`] seeded
//!   with the job's seed, so draws do not depend on batching.
//! - **Batching**: jobs sharing an [`Operator`] (same plant, N, lead, K2 within
//!   [`runner::K2_MATCH_TOL`]) advance together through one [`TrialKernel`]; every built-in
//!   kernel computes a job with the same arithmetic whatever its neighbours (the dense GEMMs run
//!   on fixed-width zero-padded column blocks), so results are bit-identical to [`run_job`]'s.
//! - **Kernels** ([`Kernel`]): dense lifted GEMM (the reference), state-space recursion in SIMD
//!   lanes (no N x N matrix; use [`Operator::new_structured`]) and FFT causal convolution;
//!   [`choose_kernel`] is the cost model. They agree to rounding (1e-9 relative, property-tested).
//! - **Markov parameters only** ([`Operator::from_markov`]): a plant known by its impulse
//!   response (no state, no free response) runs on the dense and FFT kernels, with the same
//!   bounds as any plant with those Markov blocks.
//!
//! ```
//! use ilc_core::*;
//!
//! // E3 of the publication: a regular system (D = 1), fast law, dt = 0.01 on [0, 2].
//! let plant = ContinuousPlant::from_rows(
//!     &[vec![-2.0, 3.0], vec![0.0, 1.0]],
//!     &[vec![1.0], vec![0.0]],
//!     &[vec![2.0, 0.0]],
//!     &[vec![1.0]],
//! )?
//! .zoh(0.01)?;
//! let n = samples_for_horizon(2.0, 0.01)?;
//! let law = Law::Fast.normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)?;
//! let op = Operator::new(&plant, n, Lead::Auto, &law.k2)?;
//! let yd = faer::Mat::from_fn(n, 1, |i, _| (5.0 * 0.01 * i as f64).sin());
//! let settings = RunSettings { max_trials: 30, tolerance: 1e-8, ..RunSettings::default() };
//! let job = JobInput { reference: yd.as_ref(), initial_input: None, x0: None, law: &law, settings: &settings, seed: 1 };
//! let outcome = run_job(&op, &job);
//! assert_eq!(outcome.lead, 0);
//! assert!(outcome.bounds.spectral_radius < 1.0);
//! # Ok::<(), CoreError>(())
//! ```

#![warn(missing_docs)]

mod dense;
mod dot;

pub mod bounds;
pub mod error;
pub mod expm;
pub mod kernel;
pub mod law;
pub mod markov;
pub mod norm;
pub mod operator;
pub mod plant;
pub mod quadrature;
pub mod rng;
pub mod runner;
pub mod simulate;

pub use bounds::{quadratic_roots, spectral_radius, Bounds};
pub use error::CoreError;
pub use expm::{expm, zoh};
pub use kernel::{
    choose_kernel, DenseLifted, FftConvolution, Kernel, KernelCost, PassesOnly, StateSpaceLanes,
    TrialKernel,
};
pub use law::{E0Convention, Gain, Gains, Law, NormalisedLaw};
pub use markov::{free_response, lifted_plant, markov_parameters, relative_degree};
pub use norm::Norm;
pub use operator::{Lead, Operator};
pub use plant::{
    mat_from_rows, samples_for_horizon, structural_states, ContinuousPlant, DiscretePlant,
    TransferFunction,
};
pub use rng::{Gaussian, SplitMix64};
pub use runner::{
    run_batch, run_batch_with_kernel, run_job, JobInput, JobOutcome, Perturbation, RatioCheck,
    RunSettings, Termination, TrialSignals,
};
pub use simulate::{simulate_time_domain, SimulatedTrial, Simulation};
