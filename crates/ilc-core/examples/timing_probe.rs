//! Rough timing probe (not a benchmark): bounds cost, and 64 E3 jobs x 100 trials run one
//! by one versus as one batch. `ONLY_BATCH=1` runs just the batch, for profiling.
use faer::Mat;
use ilc_core::*;
use std::time::Instant;

fn main() {
    let cp = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap();
    let plant = cp.zoh(0.01).unwrap();
    let n = 201;
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    let yd = Mat::from_fn(n, 1, |i, _| (0.05 * i as f64).sin());
    let s = RunSettings {
        max_trials: 100,
        tolerance: 0.0,
        continuous_integrals: false,
        ..RunSettings::default()
    };
    let jobs: Vec<_> = (0..64)
        .map(|_| JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &s,
            seed: 0,
        })
        .collect();
    if std::env::var("ONLY_BATCH").is_ok() {
        for _ in 0..20 {
            std::hint::black_box(run_batch(&op, &jobs, faer::Par::Seq));
        }
        return;
    }
    let t = Instant::now();
    for _ in 0..100 {
        std::hint::black_box(Bounds::compute(&op, &law, false));
    }
    println!("bounds (discrete): {:?} per job", t.elapsed() / 100);
    let t = Instant::now();
    for _ in 0..10 {
        std::hint::black_box(Bounds::compute(&op, &law, true));
    }
    println!(
        "bounds (with continuous integrals): {:?} per job",
        t.elapsed() / 10
    );
    let t = Instant::now();
    for j in &jobs {
        std::hint::black_box(run_job(&op, j));
    }
    let single = t.elapsed();
    let t = Instant::now();
    std::hint::black_box(run_batch(&op, &jobs, faer::Par::Seq));
    let batch = t.elapsed();
    println!(
        "64 jobs x 100 trials, N = 201: one by one {single:?}, batched {batch:?}, ratio {:.2}",
        single.as_secs_f64() / batch.as_secs_f64()
    );
}
