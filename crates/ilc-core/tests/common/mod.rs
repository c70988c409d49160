//! Shared helpers of the integration tests: random plants and jobs from a seed.
#![allow(dead_code)]

use faer::Mat;
use ilc_core::*;

/// A random case: plant, law, gains, lead, reference, initial input, x0.
pub struct Case {
    pub plant: DiscretePlant,
    pub law: Law,
    pub gains: Gains,
    pub lead: usize,
    pub reference: Mat<f64>,
    pub initial_input: Mat<f64>,
    pub x0: Vec<f64>,
    pub n_samples: usize,
}

pub struct Rng(pub Gaussian, pub SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(
            Gaussian::new(seed),
            SplitMix64::new(seed ^ 0xA5A5_5A5A_DEAD_BEEF),
        )
    }
    pub fn normal(&mut self) -> f64 {
        self.0.sample()
    }
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.1.next_f64()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.1.next_u64() % n as u64) as usize
    }
    pub fn mat(&mut self, r: usize, c: usize, scale: f64) -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| scale * self.0.sample())
    }
}

/// Spectral radius of a small matrix (faer eigenvalues).
pub fn spectral_radius_of(a: &Mat<f64>) -> f64 {
    if a.nrows() == 0 {
        return 0.0;
    }
    a.eigenvalues()
        .unwrap()
        .iter()
        .map(|z| z.re.hypot(z.im))
        .fold(0.0, f64::max)
}

/// A random discrete plant with the requested lead (0, 1 or 2) and spectral radius `rho`.
pub fn random_plant(
    rng: &mut Rng,
    n: usize,
    m: usize,
    r: usize,
    lead: usize,
    rho: f64,
    dt: f64,
) -> DiscretePlant {
    let n = if lead == 2 { n.max(2) } else { n };
    let mut a = rng.mat(n, n, 1.0);
    if lead == 2 {
        // Keep A[0][n-1] away from zero so that C A B != 0.
        a[(0, n - 1)] = if a[(0, n - 1)] >= 0.0 {
            0.5 + a[(0, n - 1)]
        } else {
            a[(0, n - 1)] - 0.5
        };
    }
    let sr = spectral_radius_of(&a);
    let s = if sr > 0.0 { rho / sr } else { 1.0 };
    let a = Mat::from_fn(n, n, |i, j| a[(i, j)] * s);
    let (b, c, d) = match lead {
        0 => (rng.mat(n, r, 1.0), rng.mat(m, n, 1.0), {
            let mut d = rng.mat(m, r, 1.0);
            for i in 0..m.min(r) {
                d[(i, i)] += if d[(i, i)] >= 0.0 { 0.5 } else { -0.5 };
            }
            d
        }),
        1 => (rng.mat(n, r, 1.0), rng.mat(m, n, 1.0), Mat::zeros(m, r)),
        _ => {
            let mut b = Mat::zeros(n, r);
            for k in 0..r {
                b[(n - 1, k)] = 0.5 + rng.uniform(0.0, 1.0);
            }
            let mut c = Mat::zeros(m, n);
            for i in 0..m {
                c[(i, 0)] = 0.5 + rng.uniform(0.0, 1.0);
            }
            (b, c, Mat::zeros(m, r))
        }
    };
    DiscretePlant::new(a, b, c, d, dt).unwrap()
}

/// Random gain: scalar when square (half the time), else an r x m matrix.
pub fn random_gain(rng: &mut Rng, m: usize, r: usize, scale: f64) -> Gain {
    if m == r && rng.below(2) == 0 {
        Gain::Scalar(scale * rng.normal())
    } else {
        Gain::Matrix(rng.mat(r, m, scale))
    }
}

pub fn random_case(seed: u64) -> Case {
    let mut rng = Rng::new(seed);
    let m = 1 + rng.below(2);
    let r = 1 + rng.below(2);
    let n = 1 + rng.below(3);
    let lead = rng.below(3);
    let rho = rng.uniform(0.3, 1.15);
    let dt = 0.05;
    let plant = random_plant(&mut rng, n, m, r, lead, rho, dt);
    let law = [Law::Fast, Law::OpenLoopDifference, Law::PType, Law::PdType][rng.below(4)];
    let pd_scale = if law == Law::PdType { dt } else { 1.0 };
    let gains = Gains {
        lp1: random_gain(&mut rng, m, r, 0.5),
        ld1: random_gain(&mut rng, m, r, 0.3 * pd_scale),
        lp2: random_gain(&mut rng, m, r, 0.5),
        ld2: random_gain(&mut rng, m, r, 0.3),
    };
    let n_samples = 10 + rng.below(31);
    let reference = Mat::from_fn(n_samples, m, |i, j| ((i + 1) as f64 * 0.3 + j as f64).sin());
    let initial_input = rng.mat(n_samples, r, 0.2);
    let nx = plant.n_states();
    let x0 = (0..nx).map(|_| 0.3 * rng.normal()).collect();
    Case {
        plant,
        law,
        gains,
        lead,
        reference,
        initial_input,
        x0,
        n_samples,
    }
}

/// Settings that run exactly `trials` trials and record every trial's signals.
pub fn record_all(trials: usize) -> RunSettings {
    RunSettings {
        max_trials: trials,
        tolerance: 0.0,
        stop_at_tolerance: false,
        divergence_threshold: f64::INFINITY,
        recorded_norms: vec![Norm::Lp(1.0), Norm::Lp(2.0), Norm::Lp(3.5), Norm::Sup],
        record_signals_trials: (1..=trials).collect(),
        continuous_integrals: false,
        ..RunSettings::default()
    }
}

/// Largest |a - b| / scale over a trial, where scale = max(largest |b| seen so far, 1e-300).
pub fn max_abs(m: &Mat<f64>) -> f64 {
    let mut s = 0.0_f64;
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            s = s.max(m[(i, j)].abs());
        }
    }
    s
}
