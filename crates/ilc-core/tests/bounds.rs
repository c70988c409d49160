//! Convergence bounds against simulated trials, the spectral radius against the trials'
//! first-sample recursion (ilc-math.md §5), and the kernel norms against their integrals.

mod common;

use common::*;
use faer::Mat;
use ilc_core::*;
use proptest::prelude::*;

const THEOREM_NORMS: [Norm; 4] = [Norm::Lp(1.0), Norm::Lp(2.0), Norm::Lp(3.5), Norm::Sup];

/// A regular (lam = 0) plant whose strictly causal kernel is small relative to D, and fast-law
/// gains drawn until the re-derived sufficient condition holds (deterministic per seed).
fn theorem_case(seed: u64) -> Option<(DiscretePlant, Gains, Law, usize)> {
    let mut rng = common::Rng::new(seed);
    let m = 1 + rng.below(2);
    let r = m;
    let n = 1 + rng.below(3);
    let eps = 10f64.powf(rng.uniform(-2.5, -0.7));
    let rho = rng.uniform(0.0, 0.9);
    let base = random_plant(&mut rng, n, m, r, 0, rho, 0.05);
    let b = Mat::from_fn(base.n_states(), r, |i, j| eps * base.b()[(i, j)]);
    let d = base.d().to_owned();
    let plant =
        DiscretePlant::new(base.a().to_owned(), b, base.c().to_owned(), d.clone(), 0.05).unwrap();
    // Gains near a dead-beat choice K1 ~ D^-1 (times a factor), small Ld1, some feedback.
    let dinv = {
        use faer::linalg::solvers::DenseSolveCore;
        d.partial_piv_lu().inverse()
    };
    let n_samples = 10 + rng.below(31);
    let law = [Law::Fast, Law::OpenLoopDifference, Law::PType][rng.below(3)];
    for _ in 0..40 {
        let f1 = rng.uniform(0.3, 1.3);
        let fd = rng.uniform(-0.2, 0.2);
        let f2 = rng.uniform(-0.1, 0.8);
        let fd2 = rng.uniform(-0.2, 0.2);
        let lp1 = Mat::from_fn(r, m, |i, j| f1 * dinv[(i, j)] + 0.02 * rng.normal());
        let ld1 = Mat::from_fn(r, m, |i, j| fd * dinv[(i, j)]);
        let lp2 = Mat::from_fn(r, m, |i, j| f2 * dinv[(i, j)]);
        let ld2 = Mat::from_fn(r, m, |i, j| fd2 * dinv[(i, j)]);
        let gains = Gains {
            lp1: Gain::Matrix(lp1),
            ld1: Gain::Matrix(ld1),
            lp2: Gain::Matrix(lp2),
            ld2: Gain::Matrix(ld2),
        };
        let nl = law.normalise(&gains, m, r).unwrap();
        let Ok(op) = Operator::new(&plant, n_samples, Lead::Auto, &nl.k2) else {
            continue;
        };
        if op.lead() == 0 && op.bounds(&nl).theorem_holds {
            return Some((plant, gains, law, n_samples));
        }
    }
    None
}

fn run_theorem_case(seed: u64, trials: usize) -> Option<JobOutcome> {
    let (plant, gains, law, n_samples) = theorem_case(seed)?;
    let m = plant.n_outputs();
    let nl = law.normalise(&gains, m, plant.n_inputs()).unwrap();
    let op = Operator::new(&plant, n_samples, Lead::Auto, &nl.k2).unwrap();
    let mut rng = common::Rng::new(seed ^ 77);
    let yd = Mat::from_fn(n_samples, m, |i, j| {
        (0.4 * i as f64 + j as f64).cos() + 0.3 * rng.normal()
    });
    let u1 = rng.mat(n_samples, plant.n_inputs(), 0.5);
    let x0: Vec<f64> = (0..plant.n_states()).map(|_| rng.normal()).collect();
    let mut settings = record_all(trials);
    settings.recorded_norms = THEOREM_NORMS.to_vec();
    settings.record_signals_trials.clear();
    let job = JobInput {
        reference: yd.as_ref(),
        initial_input: Some(u1.as_ref()),
        x0: Some(&x0),
        law: &nl,
        settings: &settings,
        seed,
    };
    Some(run_job(&op, &job))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// (a) Wherever rho_bar < 1 and rho_minus > 0, every trial obeys
    /// ||e_{k+1}||_p <= rho_bar max(||e_{k-1}||_p, ||e_k||_p) (1 + 1e-9), p in {1, 2, 3.5, inf}.
    /// The ratios are recomputed here from the curves (not taken from the runner's counters).
    #[test]
    fn theorem_bound_holds_for_every_trial(seed in any::<u64>()) {
        let Some(out) = run_theorem_case(seed, 25) else { return Ok(()) };
        let rb = out.bounds.rho_bar;
        prop_assert!(rb < 1.0 && out.bounds.rho_minus > 0.0);
        for (k, curve) in out.curves.iter().enumerate() {
            let scale = curve.iter().cloned().fold(0.0, f64::max);
            for t in 1..curve.len() {
                let prev2 = if t >= 2 { curve[t - 2] } else { curve[0] };
                let den = prev2.max(curve[t - 1]);
                // Absolute slack at rounding level only (the errors reach ~1e-16 of their start).
                let slack = 1e-13 * scale;
                prop_assert!(curve[t] <= rb * den * (1.0 + 1e-9) + slack,
                    "seed {seed}, norm {:?}, trial {}: {} > {rb} * {den}", out.norms[k], t + 1, curve[t]);
            }
        }
        prop_assert_eq!(out.violations, 0);
    }
}

#[test]
fn theorem_cases_are_plentiful_and_tight() {
    // The generator must really produce theorem cases, and the bound should not be vacuous.
    let mut found = 0;
    let mut tightest = 0.0_f64;
    for seed in 0..200u64 {
        if let Some(out) = run_theorem_case(seed, 25) {
            found += 1;
            assert_eq!(out.violations, 0, "seed {seed}");
            tightest = tightest.max(out.max_ratio / out.bounds.rho_bar);
        }
    }
    eprintln!("theorem cases: {found}/200, largest observed ratio / rho_bar = {tightest:.4}");
    assert!(found >= 150, "{found}");
    assert!(tightest > 0.5, "the bound is never approached: {tightest}");
}

/// The printed K1 = Lp1 + Ld1 + Ld2 gives a "bound" the trials break. A regular SISO plant
/// with D = 1 and a small kernel; open-loop difference law with Lp1 = 0.7, Ld1 = 0.3.
#[test]
fn printed_rho_bar_is_violated_by_the_trials() {
    let plant = ContinuousPlant::from_rows(&[[-1.0]], &[[1.0]], &[[0.05]], &[[1.0]])
        .unwrap()
        .zoh(0.01)
        .unwrap();
    let n = samples_for_horizon(1.0, 0.01).unwrap();
    let law = Law::OpenLoopDifference
        .normalise(&Gains::scalars(0.7, 0.3, 0.0, 0.0), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    let b = op.bounds(&law);
    let yd = Mat::from_fn(n, 1, |i, _| 1.0 + (5.0 * 0.01 * i as f64).sin());
    let settings = RunSettings {
        recorded_norms: THEOREM_NORMS.to_vec(),
        ..record_all(30)
    };
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &settings,
            seed: 0,
        },
    );
    eprintln!(
        "printed-K1 counterexample: rho_bar = {:.4} (holds: {}), rho_bar_paper = {:.4} (holds: {}), max ratio {:.4}, violations {} / printed {}",
        b.rho_bar, b.theorem_holds, b.rho_bar_paper, b.theorem_holds_paper, out.max_ratio, out.violations, out.violations_paper
    );
    assert!(b.theorem_holds && b.theorem_holds_paper);
    assert!(b.rho_bar_paper < 0.36 && b.rho_bar > 0.85);
    assert_eq!(out.violations, 0);
    assert!(out.violations_paper > 0);
    assert!(out.max_ratio > b.rho_bar_paper * 1.1);
    // Recomputed from the curves: every norm breaks the printed bound at some trial.
    for curve in &out.curves {
        let broken = (1..curve.len()).any(|t| {
            let den = curve[t - 1].max(if t >= 2 { curve[t - 2] } else { curve[0] });
            curve[t] > b.rho_bar_paper * den * (1.0 + 1e-9)
        });
        assert!(broken);
    }
}

/// For MIMO, ||I + D K2|| overstates the lower bound; the valid one uses 1/||(I + D K2)^-1||.
#[test]
fn mimo_lower_bound_valid_vs_printed() {
    let d = mat_from_rows("D", &[[1.0, 0.9], [0.0, 1.0]]).unwrap();
    let plant = DiscretePlant::new(
        Mat::from_fn(1, 1, |_, _| 0.5),
        Mat::zeros(1, 2),
        Mat::zeros(2, 1),
        d,
        0.1,
    )
    .unwrap();
    let k2 = Gain::Matrix(mat_from_rows("K2", &[[1.0, 0.0], [0.0, 1.0]]).unwrap());
    let gains = Gains {
        lp2: k2,
        ..Gains::scalars(0.0, 0.0, 0.0, 0.0)
    };
    let law = Law::Fast.normalise(&gains, 2, 2).unwrap();
    let op = Operator::new(&plant, 5, Lead::Auto, &law.k2).unwrap();
    let b = op.bounds(&law);
    // I + D K2 = [[2, 0.9], [0, 2]]: ||.|| = 2.9, ||(.)^-1|| = 0.5 + 0.225 = 0.725.
    assert!((b.rho_minus_paper - 2.9).abs() < 1e-14);
    assert!((b.rho_minus - 1.0 / 0.725).abs() < 1e-14);
    // The printed bound is false: some e has ||(I + D K2) e|| = ||e|| / 0.725 < 2.9 ||e||.
    let e: [f64; 2] = [1.0, -1.0]; // (I + D K2) e = (1.1, -2)
    let v: [f64; 2] = [2.0 * e[0] + 0.9 * e[1], 2.0 * e[1]];
    let ratio = v[0].abs().max(v[1].abs()) / e[0].abs().max(e[1].abs());
    assert!(ratio < b.rho_minus_paper && ratio >= b.rho_minus);
    // SISO: the two coincide.
    let p1 = DiscretePlant::from_rows(&[[0.5]], &[[1.0]], &[[1.0]], &[[2.0]], 0.1).unwrap();
    let l1 = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.4, 0.1), 1, 1)
        .unwrap();
    let b1 = Operator::new(&p1, 20, Lead::Auto, &l1.k2)
        .unwrap()
        .bounds(&l1);
    assert!((b1.rho_minus - b1.rho_minus_paper).abs() < 1e-15);
}

/// Fitted first-sample recurrence for a lam = 0 SISO case: returns (c1, c2, cond) of
/// x_{k+1} = c1 x_k + c2 x_{k-1} (c2 = 0 when `one_term`) by least squares over the trials,
/// with x_0 := x_1 (the e_0 convention); `cond` is the condition number of the fit.
fn fit_recurrence(x: &[f64], one_term: bool) -> (f64, f64, f64) {
    // Normal equations on rows scaled by 1/(|x_k| + |x_{k-1}|) so early and late trials weigh alike.
    let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in 0..x.len() - 1 {
        let prev = if k == 0 { x[0] } else { x[k - 1] };
        let w = 1.0 / (x[k].abs() + prev.abs());
        let (p, q, y) = (x[k] * w, prev * w, x[k + 1] * w);
        a11 += p * p;
        a12 += p * q;
        a22 += q * q;
        b1 += p * y;
        b2 += q * y;
    }
    if one_term {
        return (b1 / a11, 0.0, 1.0);
    }
    let det = a11 * a22 - a12 * a12;
    // Eigenvalues of the symmetric 2 x 2 normal matrix; cond of the design = sqrt(l_max / l_min).
    let tr = a11 + a22;
    let disc = ((a11 - a22).powi(2) + 4.0 * a12 * a12).sqrt();
    let cond = ((tr + disc) / (tr - disc).max(1e-300)).sqrt();
    (
        (b1 * a22 - b2 * a12) / det,
        (a11 * b2 - a12 * b1) / det,
        cond,
    )
}

/// A random regular SISO case for the spectral tests: returns (op, law, reference).
fn spectral_case(seed: u64) -> (Operator, NormalisedLaw, Mat<f64>) {
    let mut rng = common::Rng::new(seed);
    let order = 1 + rng.below(3);
    let rho = rng.uniform(0.2, 1.1);
    let plant = random_plant(&mut rng, order, 1, 1, 0, rho, 0.05);
    let law = [Law::Fast, Law::OpenLoopDifference, Law::PType][rng.below(3)];
    let d = plant.d()[(0, 0)];
    let g = Gains::scalars(
        rng.uniform(-0.5, 2.0) / d,
        rng.uniform(-0.6, 0.6) / d,
        rng.uniform(-0.3, 1.0) / d,
        rng.uniform(-0.3, 0.3) / d,
    );
    let nl = law.normalise(&g, 1, 1).unwrap();
    let n = 12;
    let op = Operator::new(&plant, n, Lead::Auto, &nl.k2).unwrap();
    let yd = Mat::from_fn(n, 1, |i, _| 1.0 + (0.5 * i as f64).sin());
    (op, nl, yd)
}

fn first_sample_sequence(
    op: &Operator,
    law: &NormalisedLaw,
    yd: &Mat<f64>,
    trials: usize,
) -> Vec<f64> {
    let settings = RunSettings {
        recorded_norms: vec![Norm::Sup],
        ..record_all(trials)
    };
    let out = run_job(
        op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law,
            settings: &settings,
            seed: 0,
        },
    );
    out.signals.iter().map(|s| s.e[(0, 0)]).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// (b, i) The first sample obeys (1 + D K2) e_{k+1} = (1 - D K1) e_k - D Ld1 e_{k-1}; a
    /// recurrence fitted to the simulated e_k(t_0) returns the characteristic polynomial's
    /// coefficients, and its roots give `spectral_radius`, complex roots included.
    #[test]
    fn fitted_first_sample_recurrence_gives_the_spectral_radius(seed in any::<u64>()) {
        let (op, law, yd) = spectral_case(seed);
        let d = op.markov()[(0, 0)]; // h_0 = D
        let m0 = 1.0 + d * law.k2[(0, 0)];
        let c1 = (1.0 - d * law.k1[(0, 0)]) / m0;
        let c2 = -d * law.ld1[(0, 0)] / m0;
        let x = first_sample_sequence(&op, &law, &yd, 9);
        let scale = x.iter().fold(0.0_f64, |s, v| s.max(v.abs()));
        prop_assume!(x[x.len() - 1].abs() > 1e-6 * scale); // not yet at rounding level
        let one_term = law.ld1[(0, 0)] == 0.0;
        let (f1, f2, cond) = fit_recurrence(&x, one_term);
        // e_k(t_0) carries an absolute rounding error of a few eps times the run's scale (it is a
        // difference S r - T w of large terms), so relative to the smallest |x_k| it is
        // eps * scale / min|x_k|; the fit amplifies it by at most cond^2.
        let min_x = x.iter().fold(f64::INFINITY, |s, v| s.min(v.abs()));
        let tol = 1e-14 * cond * cond * (scale / min_x);
        prop_assume!(tol < 1e-6);
        prop_assert!((f1 - c1).abs() < tol * (1.0 + c1.abs()), "c1 {f1} vs {c1} (cond {cond})");
        prop_assert!((f2 - c2).abs() < tol * (1.0 + c2.abs()), "c2 {f2} vs {c2} (cond {cond})");
        let fitted = bounds::quadratic_max_root(1.0, f1, -f2);
        let sr = op.bounds(&law).spectral_radius;
        prop_assert!((fitted - sr).abs() < 10.0 * tol.sqrt() * (1.0 + sr), "fitted {fitted} vs spectral_radius {sr}");
    }
}

#[test]
fn first_sample_ratio_tends_to_a_real_dominant_root() {
    // Cases whose roots are real with |mu2| <= 0.5 |mu1| and |mu1| >= 0.6.
    let mut tested = 0;
    let mut worst = 0.0_f64;
    for seed in 0..3000u64 {
        let (op, law, yd) = spectral_case(seed);
        let d = op.markov()[(0, 0)]; // h_0 = D
        let m0 = 1.0 + d * law.k2[(0, 0)];
        let ((r1, i1), (r2, i2)) =
            bounds::quadratic_roots(m0, 1.0 - d * law.k1[(0, 0)], d * law.ld1[(0, 0)]);
        if i1 != 0.0 || i2 != 0.0 {
            continue;
        }
        let (mu1, mu2) = if r1.abs() >= r2.abs() {
            (r1, r2)
        } else {
            (r2, r1)
        };
        if mu1.abs() < 0.6 || mu1.abs() > 1.3 || mu2.abs() > 0.5 * mu1.abs() {
            continue;
        }
        let x = first_sample_sequence(&op, &law, &yd, 21);
        if x[20] == 0.0 {
            continue;
        }
        let ratio = x[20] / x[19];
        let rel = (ratio - mu1).abs() / mu1.abs();
        worst = worst.max(rel);
        tested += 1;
        assert!(
            rel < 1e-5,
            "seed {seed}: ratio {ratio} vs dominant root {mu1}"
        );
        assert!((op.bounds(&law).spectral_radius - mu1.abs()).abs() < 1e-12);
    }
    eprintln!("first-sample ratio vs dominant real root: {tested} cases, worst relative gap {worst:e} at trial 21");
    assert!(tested >= 100, "{tested}");
}

/// (b, ii) On random cases (SISO and MIMO, lead 0-2): spectral_radius < 0.8 means the trials
/// converge to rounding level; spectral_radius > 1.05 means the first controllable sample diverges.
#[test]
fn spectral_radius_decides_convergence() {
    let (mut conv, mut div) = (0, 0);
    for seed in 0..700u64 {
        let case = random_case(seed);
        let (m, r) = (case.plant.n_outputs(), case.plant.n_inputs());
        if m != r {
            continue;
        }
        let law = case.law.normalise(&case.gains, m, r).unwrap();
        let n = 10;
        let Ok(op) = Operator::new(&case.plant, n, Lead::Fixed(case.lead), &law.k2) else {
            continue;
        };
        let sr = op.bounds(&law).spectral_radius;
        let lam = case.lead;
        // Zero error on the uncontrollable samples: yd there equals the free response (x0 = 0).
        let yd = Mat::from_fn(n, m, |i, j| {
            if i < lam {
                0.0
            } else {
                1.0 + ((i + j) as f64).sin()
            }
        });
        let settings = RunSettings {
            recorded_norms: vec![Norm::Sup],
            ..record_all(400)
        };
        let settings = RunSettings {
            record_signals_trials: vec![1, 60, 400],
            ..settings
        };
        let out = run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &law,
                settings: &settings,
                seed,
            },
        );
        if sr < 0.8 {
            conv += 1;
            let curve = &out.curves[0];
            let peak = curve.iter().cloned().fold(0.0, f64::max);
            assert_eq!(out.trials_run, 400);
            assert!(
                curve[399] <= 1e-12 * peak.max(1.0),
                "seed {seed}: sr {sr}, final {} peak {peak}",
                curve[399]
            );
        } else if sr > 1.05 {
            div += 1;
            // The first controllable sample grows like sr^k (until overflow stops the job).
            let first = out.signals.iter().find(|s| s.trial == 1).unwrap();
            let x1 = (0..m).map(|a| first.e[(lam, a)].abs()).fold(0.0, f64::max);
            let grown = match out.signals.iter().find(|s| s.trial == 400) {
                Some(s) if out.trials_run >= 400 => {
                    (0..m).map(|a| s.e[(lam, a)].abs()).fold(0.0, f64::max)
                }
                _ => f64::INFINITY,
            };
            // sr^399 > 2e9 for sr > 1.05.
            assert!(
                out.diverged || grown > 1e6 * x1,
                "seed {seed}: sr {sr}, |e(lam)| {x1} -> {grown}"
            );
        }
    }
    eprintln!("spectral decision: {conv} converging, {div} diverging cases");
    assert!(conv >= 20 && div >= 20, "{conv} {div}");
}

/// ilc-math.md §5's caveat, measured: the whole-norm decay rate over a window is not mu.
#[test]
fn whole_norm_rate_versus_spectral_radius_is_reported() {
    let plant = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(0.01)
    .unwrap();
    let n = samples_for_horizon(2.0, 0.01).unwrap();
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    let b = op.bounds(&law);
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.01 * i as f64).sin());
    let settings = RunSettings {
        recorded_norms: vec![Norm::Lp(2.0)],
        ..record_all(300)
    };
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &settings,
            seed: 0,
        },
    );
    let c = &out.curves[0];
    // Rate over the window where the norm falls from 1e-3 to 1e-12 of its start.
    let start = c[0];
    let a = c.iter().position(|&v| v < 1e-3 * start);
    let z = c.iter().position(|&v| v < 1e-12 * start);
    if let (Some(a), Some(z)) = (a, z) {
        let rate = (c[z] / c[a]).powf(1.0 / (z - a) as f64);
        eprintln!(
            "E3 fast law: spectral_radius {:.4}, whole-L2 rate over trials {}..{} = {:.4} ({:+.1}%)",
            b.spectral_radius,
            a + 1,
            z + 1,
            rate,
            100.0 * (rate / b.spectral_radius - 1.0)
        );
        assert!(rate < 1.0);
    }
    // E3 (publication's gains): the sufficient condition is computed, not assumed.
    eprintln!(
        "E3 bounds: rho_minus {:.4}, rho_1 {:.4}, rho_2 {:.4}, rho_bar {:.4}, rho_bar_paper {:.4}, holds {} / printed {}",
        b.rho_minus, b.rho_1, b.rho_2, b.rho_bar, b.rho_bar_paper, b.theorem_holds, b.theorem_holds_paper
    );
    assert!(b.spectral_radius < 1.0);
}

/// (c) The discrete kappa tends to the continuous integral as dt -> 0, and never exceeds it
/// (||int M|| <= int ||M||, and h_j = int over one step of C e^(A t) B).
#[test]
fn discrete_kappa_tends_to_the_continuous_integral() {
    // E3: C e^(At) B = 2 e^(-2t) > 0, so the sum equals the integral (1 - e^-4) |K| exactly.
    let e3 = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap();
    let k = 0.7;
    let law = Law::Fast
        .normalise(&Gains::scalars(0.0, 0.0, k, 0.0), 1, 1)
        .unwrap();
    let exact = (1.0 - f64::exp(-4.0)) * k;
    let op = Operator::new(
        &e3.zoh(0.01).unwrap(),
        samples_for_horizon(2.0, 0.01).unwrap(),
        Lead::Auto,
        &law.k2,
    )
    .unwrap();
    let b = Bounds::compute(&op, &law, true);
    // The operator-free path gives the same numbers.
    let b2 = Bounds::for_plant(
        &e3.zoh(0.01).unwrap(),
        samples_for_horizon(2.0, 0.01).unwrap(),
        Lead::Auto,
        &law,
        true,
    )
    .unwrap();
    assert_eq!(b, b2);
    assert!((b.kappa_k2_continuous.unwrap() - exact).abs() < 1e-10 * exact);
    assert!(
        (b.kappa_k2 - exact).abs() < 1e-12 * exact,
        "{} vs {exact}",
        b.kappa_k2
    );

    // Oscillating, MIMO and with sign changes: first-order convergence from below.
    let mut rng = common::Rng::new(5);
    for case in 0..6 {
        let n = 2 + case % 2;
        let m = 1 + case % 2;
        let a = Mat::from_fn(
            n,
            n,
            |i, j| if i == j { -0.5 } else { 0.0 } + 3.0 * rng.normal(),
        );
        let cp = ContinuousPlant::new(
            a,
            rng.mat(n, m, 1.0),
            rng.mat(m, n, 1.0),
            Mat::from_fn(m, m, |i, j| if i == j { 1.0 } else { 0.0 }),
        )
        .unwrap();
        let k2 = Gain::Matrix(rng.mat(m, m, 0.5));
        let law = Law::Fast
            .normalise(
                &Gains {
                    lp2: k2,
                    ..Gains::scalars(0.0, 0.0, 0.0, 0.0)
                },
                m,
                m,
            )
            .unwrap();
        let mut prev_gap = f64::INFINITY;
        let mut kc = 0.0;
        for &dt in &[0.02, 0.002, 0.0002] {
            let ns = samples_for_horizon(1.0, dt).unwrap();
            let b = Bounds::for_plant(&cp.zoh(dt).unwrap(), ns, Lead::Auto, &law, true).unwrap();
            kc = b.kappa_k2_continuous.unwrap();
            // The SISO shortcut |K| int |C e^(At) B| equals the general integrand.
            let direct = bounds::continuous_kappa(
                cp.a(),
                cp.b(),
                cp.c(),
                law.k2.as_ref(),
                (ns - 1) as f64 * dt,
            );
            assert!((direct - kc).abs() <= 1e-9 * kc, "{direct} vs {kc}");
            let gap = kc - b.kappa_k2;
            assert!(
                gap >= -1e-9 * kc,
                "case {case}, dt {dt}: discrete {} above continuous {kc}",
                b.kappa_k2
            );
            assert!(
                gap < prev_gap * 0.5 || gap < 1e-9 * kc,
                "case {case}, dt {dt}: gap {gap} vs {prev_gap}"
            );
            prev_gap = gap;
        }
        assert!(
            prev_gap < 2e-3 * kc,
            "case {case}: final gap {prev_gap} of {kc}"
        );
    }
}

#[test]
fn quadrature_closed_forms() {
    let q = quadrature::integrate(|t: f64| t.sin().abs(), 0.0, 10.0, 1e-14, 1e-12);
    let want = 6.0 + 1.0 + (10.0f64).cos(); // |sin| over [0, 3 pi] is 6; over [3 pi, 10] it is cos 10 - cos 3 pi
    assert!((q.value - want).abs() < 1e-10, "{} vs {want}", q.value);
    let q = quadrature::integrate(|t: f64| (-3.0 * t).exp(), 0.0, 2.0, 1e-15, 1e-13);
    assert!((q.value - (1.0 - (-6.0f64).exp()) / 3.0).abs() < 1e-14);
}

/// The PD condition: discrete rho_pd (exact for the simulation) tends to Note 2's
/// continuous value as dt -> 0 (D = 0 plant, lead 1).
#[test]
fn pd_condition_discrete_tends_to_note_2() {
    let cp = ContinuousPlant::from_rows(
        &[vec![0.0, 1.0], vec![-4.0, -1.0]],
        &[vec![0.0], vec![2.0]],
        &[vec![1.0, 0.0]],
        &[vec![0.0]],
    )
    .unwrap();
    let law = Law::PdType
        .normalise(&Gains::scalars(0.8, 0.3, 0.0, 0.0), 1, 1)
        .unwrap();
    let mut prev = f64::INFINITY;
    let mut note2 = 0.0;
    for &dt in &[0.01, 0.001, 0.0001] {
        let b = Bounds::for_plant(
            &cp.zoh(dt).unwrap(),
            samples_for_horizon(1.0, dt).unwrap(),
            Lead::Auto,
            &law,
            true,
        )
        .unwrap();
        assert_eq!(b.lead, 1);
        note2 = b.pd_note2_continuous.unwrap();
        let gap = (b.rho_pd.unwrap() - note2).abs();
        assert!(gap < prev * 0.5, "dt {dt}: gap {gap} vs {prev}");
        assert_eq!(b.rho_pd, Some(b.rho_2));
        prev = gap;
    }
    // |1 - C B Ld| = |1 - 2 * 0.3| = 0.4 is the head of Note 2.
    assert!(note2 > 0.4 && prev < 1e-3 * note2, "{note2} {prev}");
}

/// The lam > 0 extension of the bound (Markov blocks shifted by the lead, norms on the
/// controllable samples) holds for every trial when the error on the first lam samples is zero.
#[test]
fn extended_bound_holds_with_lead_one() {
    use faer::linalg::solvers::DenseSolveCore;
    let mut found = 0;
    let mut tightest = 0.0_f64;
    for seed in 0..300u64 {
        let mut rng = common::Rng::new(seed + 9000);
        let m = 1 + rng.below(2);
        // n >= m so that h_1 = C B can be invertible (n = 1 < m = 2 gives a rank-one h_1).
        let order = m + rng.below(2);
        let rho = rng.uniform(0.0, 0.5);
        let plant = random_plant(&mut rng, order, m, m, 1, rho, 0.05);
        let n_samples = 10 + rng.below(21);
        let h1 = markov_parameters(&plant, 2)
            .as_ref()
            .submatrix(m, 0, m, m)
            .to_owned();
        let h1inv = h1.partial_piv_lu().inverse();
        if max_abs(&h1inv) > 1e3 {
            continue;
        }
        let (f1, fd, f2) = (
            rng.uniform(0.5, 1.2),
            rng.uniform(-0.1, 0.1),
            rng.uniform(-0.05, 0.05),
        );
        let g = |f: f64| Gain::Matrix(Mat::from_fn(m, m, |i, j| f * h1inv[(i, j)]));
        let gains = Gains {
            lp1: g(f1),
            ld1: g(fd),
            lp2: g(f2),
            ld2: Gain::Matrix(Mat::zeros(m, m)),
        };
        let law = Law::Fast.normalise(&gains, m, m).unwrap();
        let Ok(op) = Operator::new(&plant, n_samples, Lead::Auto, &law.k2) else {
            continue;
        };
        let b = op.bounds(&law);
        if op.lead() != 1 || !b.theorem_holds {
            continue;
        }
        found += 1;
        // yd(0) = 0 = free response at x0 = 0: the uncontrollable error is zero.
        let yd = Mat::from_fn(n_samples, m, |i, j| {
            if i == 0 {
                0.0
            } else {
                (0.3 * i as f64 + j as f64).sin()
            }
        });
        let settings = RunSettings {
            recorded_norms: THEOREM_NORMS.to_vec(),
            record_signals_trials: vec![],
            ..record_all(25)
        };
        let out = run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &law,
                settings: &settings,
                seed,
            },
        );
        assert_eq!(out.uncontrollable_error_sup, 0.0);
        assert!(out.bound_check_applicable);
        for curve in &out.curves {
            let scale = curve.iter().cloned().fold(0.0, f64::max);
            for t in 1..curve.len() {
                let den = curve[t - 1].max(if t >= 2 { curve[t - 2] } else { curve[0] });
                assert!(
                    curve[t] <= b.rho_bar * den * (1.0 + 1e-9) + 1e-13 * scale,
                    "seed {seed}, trial {}: {} > {} * {den}; m {m}, N {n_samples}, {b:?}, curve {:?}",
                    t + 1,
                    curve[t],
                    b.rho_bar,
                    &curve[..4]
                );
            }
        }
        assert_eq!(out.violations, 0);
        tightest = tightest.max(out.max_ratio / b.rho_bar);
    }
    eprintln!("lead-1 extension: {found}/300 cases satisfy the condition; largest ratio / rho_bar = {tightest:.4}");
    assert!(found >= 50, "{found}");
}
