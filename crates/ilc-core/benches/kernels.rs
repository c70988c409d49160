//! Per-trial cost of each trial kernel as N grows: one job alone and a batch of 64 jobs.
//!
//! `cargo bench -p ilc-core --bench kernels -- --quick` (short measurement times). Each
//! iteration is one closed-loop trial (`closed_loop`, e = S r - T w) of every job in the call;
//! criterion's throughput is set in elements = jobs, so "elem/s" is trials per second per thread.
//! `closed_loop_trial_2threads` runs the lane kernel on both cores (trials/s over both threads).
//! The dense kernel stops at N = 4000 (its N x N operators are 2 x 128 MB at N = 4000 for SISO
//! and 2 x 2 GB at N = 16000).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use faer::{Mat, Par};
use ilc_core::*;
use std::time::Duration;

mod e3_jobs;
use e3_jobs::{e3, E3Jobs};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("closed_loop_trial");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(800))
        .sample_size(10);
    for n in [100usize, 201, 500, 1000, 4000, 16000] {
        let plant = e3(n);
        let k2 = Mat::from_fn(1, 1, |_, _| 0.1);
        for kernel in [Kernel::DenseLifted, Kernel::StateSpace, Kernel::Fft] {
            if kernel == Kernel::DenseLifted && n > 4000 {
                continue;
            }
            let op = if kernel.needs_dense() {
                Operator::new(&plant, n, Lead::Auto, &k2).unwrap()
            } else {
                Operator::new_structured(&plant, n, Lead::Auto, &k2).unwrap()
            };
            for jobs in [1usize, 64, 256] {
                let w = Mat::from_fn(n, jobs, |i, j| ((i + 3 * j) as f64 * 0.01).sin());
                let sr = Mat::from_fn(n, jobs, |i, j| ((i * j) as f64 * 0.02).cos());
                let mut e = Mat::<f64>::zeros(n, jobs);
                let mut k = kernel.instantiate(&op);
                group.throughput(Throughput::Elements(jobs as u64));
                group.bench_with_input(
                    BenchmarkId::new(format!("{}/jobs{jobs}", kernel.name()), n),
                    &n,
                    |b, _| {
                        b.iter(|| {
                            k.closed_loop(&op, w.as_ref(), sr.as_ref(), e.as_mut(), Par::Seq);
                        })
                    },
                );
            }
        }
    }
    group.finish();
}

/// The lane kernel on 2 threads (the machine's cores), as the engine runs it: each thread owns
/// a kernel and one batch of 64 jobs (the engine's default batch) and runs 50 trials per
/// iteration (so thread start-up is a small part of an iteration). "elem/s" is trials per second
/// over both threads, N = 201, n = 2.
fn two_threads(c: &mut Criterion) {
    let mut group = c.benchmark_group("closed_loop_trial_2threads");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1500))
        .sample_size(10);
    let (n, jobs, trials) = (201usize, 128usize, 50usize);
    let plant = e3(n);
    let k2 = Mat::from_fn(1, 1, |_, _| 0.1);
    let op = Operator::new_structured(&plant, n, Lead::Auto, &k2).unwrap();
    let half = jobs / 2;
    let w = Mat::from_fn(n, half, |i, j| ((i + 3 * j) as f64 * 0.01).sin());
    let sr = Mat::from_fn(n, half, |i, j| ((i * j) as f64 * 0.02).cos());
    let mut outs = [Mat::<f64>::zeros(n, half), Mat::<f64>::zeros(n, half)];
    let mut kernels = [
        Kernel::StateSpace.instantiate(&op),
        Kernel::StateSpace.instantiate(&op),
    ];
    group.throughput(Throughput::Elements((jobs * trials) as u64));
    group.bench_function(BenchmarkId::new("state-space/jobs2x64", n), |b| {
        b.iter(|| {
            std::thread::scope(|s| {
                for (k, e) in kernels.iter_mut().zip(outs.iter_mut()) {
                    let (op, w, sr) = (&op, &w, &sr);
                    s.spawn(move || {
                        for _ in 0..trials {
                            k.closed_loop(op, w.as_ref(), sr.as_ref(), e.as_mut(), Par::Seq);
                        }
                    });
                }
            })
        })
    });
    group.finish();
}

/// Whole jobs through the runner (per-job setup and bounds, then per trial the learning input,
/// the trial, the norms and the bookkeeping), E3, fast law, N = 201, curves in L1, L2 and sup:
/// the state-space kernel on the runner's lane path and on the job-major path ([`PassesOnly`]),
/// on one thread and on 2 threads (64 jobs per thread and call, as the engine batches them), with
/// 50 trials per job (bench-e3) and, for the lane path, 500 (the per-job setup amortised: the
/// per-trial rate). "elem/s" is trials per second. `2threads` starts two threads per call, whose
/// first batch allocates its lane blocks; `2pool` runs on a persistent 2-thread rayon pool, whose
/// threads keep their blocks between calls, as the engine's workers do.
fn runner(c: &mut Criterion) {
    let mut group = c.benchmark_group("runner_trials");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1500))
        .sample_size(10);
    let (n, jobs, trials) = (201usize, 64usize, 50usize);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("a 2-thread pool");
    let set = E3Jobs::new(n, jobs);
    for trials in [trials, 10 * trials] {
        let settings = E3Jobs::settings(trials);
        let inputs = set.inputs(&settings);
        let run = |lanes: bool| set.run(&inputs, lanes);
        for (name, lanes) in [("lane-path", true), ("job-major", false)] {
            // The 500-trial runs (per-job setup amortised) only for the lane path.
            if trials > 50 && !lanes {
                continue;
            }
            let id = |threads: &str| format!("{name}/{threads}/trials{trials}");
            group.throughput(Throughput::Elements((jobs * trials) as u64));
            group.bench_function(BenchmarkId::new(id("1thread"), n), |b| {
                b.iter(|| run(lanes))
            });
            group.throughput(Throughput::Elements((2 * jobs * trials) as u64));
            group.bench_function(BenchmarkId::new(id("2threads"), n), |b| {
                b.iter(|| {
                    std::thread::scope(|s| {
                        let run = &run;
                        let a = s.spawn(move || run(lanes));
                        let b = s.spawn(move || run(lanes));
                        (a.join().unwrap(), b.join().unwrap())
                    })
                })
            });
            group.bench_function(BenchmarkId::new(id("2pool"), n), |b| {
                b.iter(|| pool.join(|| run(lanes), || run(lanes)))
            });
        }
    }
    // The n = 2 figure on a minimal second-order plant (the kernel runs E3 on one state).
    let set = E3Jobs::on(&e3_jobs::e3_minimal2(n), n, jobs);
    for trials in [trials, 10 * trials] {
        let settings = E3Jobs::settings(trials);
        let inputs = set.inputs(&settings);
        let run = || set.run(&inputs, true);
        group.throughput(Throughput::Elements((2 * jobs * trials) as u64));
        let id = format!("lane-path-minimal2/2threads/trials{trials}");
        group.bench_function(BenchmarkId::new(id, n), |b| {
            b.iter(|| {
                std::thread::scope(|s| {
                    let a = s.spawn(run);
                    let b = s.spawn(run);
                    (a.join().unwrap(), b.join().unwrap())
                })
            })
        });
        let id = format!("lane-path-minimal2/2pool/trials{trials}");
        group.bench_function(BenchmarkId::new(id, n), |b| b.iter(|| pool.join(run, run)));
    }
    group.finish();
}

/// Building the operator the FFT kernel runs on, as the engine does for a plant given by its
/// Markov parameters: [`Operator::from_markov`] and the Markov blocks of T and S (block forward
/// substitution, O(N^2) with K2 != 0), E3 with K2 = 0.1. The longest horizons of a study pay
/// this once per (plant, N, K2).
fn operator_build(c: &mut Criterion) {
    let mut group = c.benchmark_group("operator_build");
    group
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1500))
        .sample_size(10);
    let k2 = Mat::from_fn(1, 1, |_, _| 0.1);
    for n in [1000usize, 4000, 16000] {
        let h = markov_parameters(&e3(n), n);
        let dt = 2.0 / (n - 1) as f64;
        group.bench_function(BenchmarkId::new("markov-t-s-blocks", n), |b| {
            b.iter(|| {
                let op = Operator::from_markov(h.as_ref(), 1, dt, n, Lead::Auto, &k2).unwrap();
                op.t_blocks()[(n - 1, 0)]
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench, two_threads, runner, operator_build);
criterion_main!(benches);
