//! CPU time per trial of the runner (this thread's on-CPU time from /proc/thread-self/schedstat,
//! so the figure holds on a busy machine, unlike wall-clock benchmarks): E3, fast law, N = 201,
//! 64 jobs x 50 trials per call, curves in L1, L2 and sup; the state-space kernel on the lane
//! path and on the job-major path, and the bounds alone.
//!
//! `cargo run --release -p ilc-core --example runner_cpu [calls]`

use faer::{Mat, Par};
use ilc_core::*;

fn cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let calls: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let (n, jobs, trials) = (201usize, 64usize, 50usize);
    let plant = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(0.01)
    .unwrap();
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
    let op = Operator::new_structured(&plant, n, Lead::Auto, &laws[0].k2).unwrap();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * i as f64 * 0.01).sin());
    let settings = RunSettings {
        max_trials: trials,
        stop_at_tolerance: false,
        continuous_integrals: false,
        ..RunSettings::default()
    };
    let inputs: Vec<JobInput<'_>> = laws
        .iter()
        .map(|law| JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law,
            settings: &settings,
            seed: 1,
        })
        .collect();
    let per_trial = |f: &mut dyn FnMut()| {
        f();
        let t0 = cpu_ns();
        for _ in 0..calls {
            f();
        }
        (cpu_ns() - t0) as f64 / (calls * jobs * trials) as f64
    };
    let lanes = per_trial(&mut || {
        let mut k = StateSpaceLanes::new(&op);
        std::hint::black_box(run_batch_with_kernel(&op, &inputs, &mut k, Par::Seq));
    });
    let major = per_trial(&mut || {
        let mut k = PassesOnly(StateSpaceLanes::new(&op));
        std::hint::black_box(run_batch_with_kernel(&op, &inputs, &mut k, Par::Seq));
    });
    let bounds = per_trial(&mut || {
        for law in &laws {
            std::hint::black_box(Bounds::compute(&op, law, false));
        }
    });
    println!(
        "CPU ns per trial: lane path {lanes:.1} ({:.2} M trials/s/thread), job-major {major:.1}, \
         of which bounds {bounds:.1}; lane path without bounds {:.1} ({:.2} M trials/s/thread)",
        1e3 / lanes,
        lanes - bounds,
        1e3 / (lanes - bounds)
    );
}
