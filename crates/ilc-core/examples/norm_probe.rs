//! Micro timing of the norms on 201 samples (not a benchmark).
use ilc_core::Norm;
use std::time::Instant;
fn main() {
    let a: Vec<f64> = (0..201)
        .map(|i| ((i as f64) * 0.3).sin().abs() * 1e-3)
        .collect();
    for norm in [
        Norm::Lp(1.0),
        Norm::Lp(2.0),
        Norm::Sup,
        Norm::Lp(3.5),
        Norm::Lambda(2.0),
    ] {
        let t = Instant::now();
        let mut s = 0.0;
        for _ in 0..100_000 {
            s += norm.eval_maxima(std::hint::black_box(&a), 0.01);
        }
        println!("{:?}: {:?} per eval ({s})", norm, t.elapsed() / 100_000);
    }
}
