//! No allocation per trial: a counting global allocator shows that a run of 300 trials
//! allocates exactly as often as a run of 20 (deterministic, perturbed and batched runs).
//!
//! Allocations are counted per thread: the test harness's own thread allocates when it
//! starts waiting for the test's result, and under load that can fall inside a counted
//! window (seen in CI: 51 vs 55 with a process-wide counter). The runner is sequential, so
//! the calling thread's count is the whole of its allocations.

use faer::{Mat, Par};
use ilc_core::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    // Const-initialised, no destructor: touching it never allocates.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn bump() {
    // `try_with`: allocations during thread teardown are not counted (and must not panic).
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<F: FnOnce() -> R, R>(f: F) -> (usize, R) {
    let before = ALLOCS.with(Cell::get);
    let r = f();
    (ALLOCS.with(Cell::get) - before, r)
}

#[test]
fn trial_loop_does_not_allocate() {
    // The counter sees this thread's allocations (so equal counts below mean something).
    let (probe, v) = count(|| std::hint::black_box(vec![1u8; 64]));
    assert_eq!((probe, v.len()), (1, 64));
    let plant = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(0.02)
    .unwrap();
    let n = samples_for_horizon(2.0, 0.02).unwrap();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.02 * i as f64).sin());
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    for p in [
        Perturbation::default(),
        Perturbation {
            x0_sigma: 0.01,
            noise_sigma: 1e-3,
        },
    ] {
        let settings = |trials| RunSettings {
            max_trials: trials,
            tolerance: 0.0,
            divergence_threshold: f64::INFINITY,
            recorded_norms: vec![
                Norm::Lp(1.0),
                Norm::Lp(2.0),
                Norm::Lp(3.5),
                Norm::Sup,
                Norm::Lambda(2.0),
            ],
            record_signals_trials: vec![1, 10],
            perturbation: p,
            continuous_integrals: false,
            ..RunSettings::default()
        };
        let (s20, s300) = (settings(20), settings(300));
        let job = |s| JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: s,
            seed: 9,
        };
        let _ = run_job(&op, &job(&s20));
        let (a20, o20) = count(|| run_job(&op, &job(&s20)));
        let (a300, o300) = count(|| run_job(&op, &job(&s300)));
        assert_eq!((o20.trials_run, o300.trials_run), (20, 300));
        assert_eq!(
            a20, a300,
            "allocations: {a20} for 20 trials, {a300} for 300 ({p:?})"
        );
        // Batched: five jobs.
        let jobs20: Vec<_> = (0..5).map(|_| job(&s20)).collect();
        let jobs300: Vec<_> = (0..5).map(|_| job(&s300)).collect();
        // Warm-up: the GEMM may grow a thread-local packing buffer once for a new shape.
        let _ = run_batch(&op, &jobs20, Par::Seq);
        let (b20, _) = count(|| run_batch(&op, &jobs20, Par::Seq));
        let (b300, _) = count(|| run_batch(&op, &jobs300, Par::Seq));
        assert_eq!(b20, b300);
        // The state-space kernel: the runner's lane path (deterministic jobs; 37 of them fill a
        // full lane block and two tail blocks) and the job-major path (perturbed jobs).
        let jobs20: Vec<_> = (0..37).map(|_| job(&s20)).collect();
        let jobs300: Vec<_> = (0..37).map(|_| job(&s300)).collect();
        let lanes = |jobs: &[JobInput<'_>]| {
            let mut k = StateSpaceLanes::new(&op);
            run_batch_with_kernel(&op, jobs, &mut k, Par::Seq)
        };
        let _ = lanes(&jobs20);
        let (l20, o20) = count(|| lanes(&jobs20));
        let (l300, o300) = count(|| lanes(&jobs300));
        assert_eq!((o20[36].trials_run, o300[36].trials_run), (20, 300));
        assert_eq!(
            l20, l300,
            "state-space allocations: {l20} for 20 trials, {l300} for 300 ({p:?})"
        );
    }
}
