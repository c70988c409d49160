//! The E3 plant and the bench-e3 job set (fast law, Lp1 varied, N samples over [0, 2], curves in
//! L1, L2 and sup, no early stop), shared by the `kernels` benchmark and the `runner_cpu` example.
#![allow(dead_code)]

use faer::{Mat, Par};
use ilc_core::*;

/// E3 of the publication (SISO, n = 2, D = 1), sampled with N = `n` samples over [0, 2].
pub fn e3(n: usize) -> DiscretePlant {
    e3_driven(n, 0.0)
}

/// E3 with both states driven (B = [1, 1]^T): a minimal second-order plant of E3's shape. E3
/// itself has an uncontrollable state, which the state-space kernel drops (it runs E3 as a
/// first-order recursion), so this is the plant for figures "at n = 2".
pub fn e3_minimal2(n: usize) -> DiscretePlant {
    e3_driven(n, 1.0)
}

/// E3 with B = [1, b2]^T.
fn e3_driven(n: usize, b2: f64) -> DiscretePlant {
    ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![b2]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(2.0 / (n - 1) as f64)
    .unwrap()
}

/// `jobs` fast-law jobs on E3 sharing one structured operator (Lp1 from 0 to 0.6).
pub struct E3Jobs {
    pub op: Operator,
    pub laws: Vec<NormalisedLaw>,
    pub yd: Mat<f64>,
}

impl E3Jobs {
    pub fn new(n: usize, jobs: usize) -> Self {
        Self::on(&e3(n), n, jobs)
    }

    /// The same jobs on another SISO plant.
    pub fn on(plant: &DiscretePlant, n: usize, jobs: usize) -> Self {
        let laws: Vec<NormalisedLaw> = (0..jobs)
            .map(|j| {
                let gains = Gains {
                    lp1: Gain::Scalar(0.6 * j as f64 / jobs as f64),
                    ld1: Gain::Scalar(0.1),
                    lp2: Gain::Scalar(0.2),
                    ld2: Gain::Scalar(0.1),
                };
                Law::Fast.normalise(&gains, 1, 1).unwrap()
            })
            .collect();
        let op = Operator::new_structured(plant, n, Lead::Auto, &laws[0].k2).unwrap();
        let yd = Mat::from_fn(n, 1, |i, _| (5.0 * i as f64 * 0.01).sin());
        Self { op, laws, yd }
    }

    /// Exactly `trials` trials per job, curves in L1, L2 and sup.
    pub fn settings(trials: usize) -> RunSettings {
        RunSettings {
            max_trials: trials,
            stop_at_tolerance: false,
            continuous_integrals: false,
            ..RunSettings::default()
        }
    }

    /// The jobs with `settings`.
    pub fn inputs<'a>(&'a self, settings: &'a RunSettings) -> Vec<JobInput<'a>> {
        self.laws
            .iter()
            .map(|law| JobInput {
                reference: self.yd.as_ref(),
                initial_input: None,
                x0: None,
                law,
                settings,
                seed: 1,
            })
            .collect()
    }

    /// Runs `inputs` on the state-space kernel: the runner's lane path, or (`lanes` false) its
    /// job-major path ([`PassesOnly`]).
    pub fn run(&self, inputs: &[JobInput<'_>], lanes: bool) -> Vec<JobOutcome> {
        let op = &self.op;
        if lanes {
            run_batch_with_kernel(op, inputs, &mut StateSpaceLanes::new(op), Par::Seq)
        } else {
            let mut k = PassesOnly(StateSpaceLanes::new(op));
            run_batch_with_kernel(op, inputs, &mut k, Par::Seq)
        }
    }
}
