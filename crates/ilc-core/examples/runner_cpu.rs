//! CPU time per trial of the runner (this thread's on-CPU time from /proc/thread-self/schedstat,
//! so the figure holds on a busy machine, unlike wall-clock benchmarks): E3, fast law, N = 201,
//! 64 jobs x 50 trials per call, curves in L1, L2 and sup; the state-space kernel on the lane
//! path and on the job-major path, and the bounds alone.
//!
//! `cargo run --release -p ilc-core --example runner_cpu [calls] [N] [plant]` (N samples, default
//! 201; plant `e3` (default: the kernel runs it on its one structural state) or `minimal2` (E3 with
//! both states driven, a minimal n = 2 plant))

use ilc_core::Bounds;

#[path = "../benches/e3_jobs/mod.rs"]
mod e3_jobs;
use e3_jobs::{e3, e3_minimal2, E3Jobs};

/// This thread's on-CPU nanoseconds. The yield first makes the kernel bring the figure up to
/// date (it is otherwise only updated at scheduler ticks and switches).
fn cpu_ns() -> u64 {
    std::thread::yield_now();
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
    let n: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(201);
    let plant = match std::env::args().nth(3).as_deref() {
        None | Some("e3") => e3(n),
        Some("minimal2") => e3_minimal2(n),
        Some(other) => {
            eprintln!("runner_cpu: unknown plant {other:?} (use e3 or minimal2)");
            std::process::exit(2);
        }
    };
    let (jobs, trials) = (64usize, 50usize);
    let set = E3Jobs::on(&plant, n, jobs);
    let settings = E3Jobs::settings(trials);
    let inputs = set.inputs(&settings);
    let per_trial = |f: &mut dyn FnMut()| {
        f();
        let t0 = cpu_ns();
        for _ in 0..calls {
            f();
        }
        (cpu_ns() - t0) as f64 / (calls * jobs * trials) as f64
    };
    let lanes = per_trial(&mut || {
        std::hint::black_box(set.run(&inputs, true));
    });
    let major = per_trial(&mut || {
        std::hint::black_box(set.run(&inputs, false));
    });
    let bounds = per_trial(&mut || {
        for law in &set.laws {
            std::hint::black_box(Bounds::compute(&set.op, law, false));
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
