//! Plants, transfer functions, Markov parameters, lifted operators and their errors.

mod common;

use common::*;
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::Mat;
use ilc_core::*;

#[test]
fn shape_errors_name_the_matrix() {
    let ok2 = [vec![0.0, 1.0], vec![-1.0, 0.0]];
    let col = [vec![0.0], vec![1.0]];
    let row = [vec![1.0, 0.0]];
    let d = [vec![0.0]];
    let e = ContinuousPlant::from_rows(&[vec![0.0, 1.0]], &col[..1], &row, &d).unwrap_err();
    assert_eq!(
        e,
        CoreError::NotSquare {
            matrix: "A",
            rows: 1,
            cols: 2
        }
    );
    let e = ContinuousPlant::from_rows(&ok2, &[vec![1.0]], &row, &d).unwrap_err();
    assert!(
        matches!(
            e,
            CoreError::ShapeMismatch {
                matrix: "B",
                rows: 1,
                cols: 1,
                expected_rows: 2,
                ..
            }
        ),
        "{e}"
    );
    let e = ContinuousPlant::from_rows(&ok2, &col, &[vec![1.0, 0.0, 0.0]], &d).unwrap_err();
    assert!(
        matches!(
            e,
            CoreError::ShapeMismatch {
                matrix: "C",
                cols: 3,
                expected_cols: 2,
                ..
            }
        ),
        "{e}"
    );
    let e = ContinuousPlant::from_rows(&ok2, &col, &row, &[vec![0.0, 1.0]]).unwrap_err();
    assert!(matches!(
        e,
        CoreError::ShapeMismatch {
            matrix: "D",
            rows: 1,
            cols: 2,
            expected_rows: 1,
            expected_cols: 1,
            ..
        }
    ));
    let e = ContinuousPlant::from_rows(&[vec![0.0, 1.0], vec![1.0]], &col, &row, &d).unwrap_err();
    assert_eq!(
        e,
        CoreError::RaggedRows {
            matrix: "A",
            row: 1,
            len: 1,
            expected: 2
        }
    );
    let e =
        ContinuousPlant::from_rows(&ok2, &[vec![0.0], vec![f64::INFINITY]], &row, &d).unwrap_err();
    assert!(matches!(
        e,
        CoreError::NonFinite {
            matrix: "B",
            row: 1,
            col: 0,
            ..
        }
    ));
    let e = DiscretePlant::from_rows(&ok2, &col, &row, &d, 0.0).unwrap_err();
    assert_eq!(e, CoreError::InvalidDt { dt: 0.0 });
    let e = DiscretePlant::from_rows(&ok2, &col, &row, &d, -0.1).unwrap_err();
    assert_eq!(e, CoreError::InvalidDt { dt: -0.1 });
    // The message names matrix and shapes.
    let msg = ContinuousPlant::from_rows(&ok2, &[vec![1.0]], &row, &d)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("matrix B is 1x1, expected 2x1"), "{msg}");
}

#[test]
fn horizon_sampling() {
    assert_eq!(samples_for_horizon(2.0, 0.01).unwrap(), 201);
    assert_eq!(samples_for_horizon(1.0, 0.02).unwrap(), 51);
    assert_eq!(samples_for_horizon(0.0, 0.1).unwrap(), 1);
    assert_eq!(samples_for_horizon(1.0, 0.001).unwrap(), 1001);
    assert!(matches!(
        samples_for_horizon(1.0, 0.3),
        Err(CoreError::HorizonNotMultiple { .. })
    ));
    assert!(matches!(
        samples_for_horizon(-1.0, 0.1),
        Err(CoreError::InvalidHorizon { .. })
    ));
    assert!(matches!(
        samples_for_horizon(1.0, 0.0),
        Err(CoreError::InvalidDt { .. })
    ));
    assert!(matches!(
        samples_for_horizon(f64::NAN, 0.1),
        Err(CoreError::InvalidHorizon { .. })
    ));
}

/// C (s I - A)^-1 B + D at a real point s.
fn eval_realisation(p: &ContinuousPlant, s: f64) -> f64 {
    let n = p.n_states();
    let d = p.d()[(0, 0)];
    if n == 0 {
        return d;
    }
    let si_a = Mat::from_fn(n, n, |i, j| (if i == j { s } else { 0.0 }) - p.a()[(i, j)]);
    let x = si_a.partial_piv_lu().solve(p.b());
    (0..n).map(|k| p.c()[(0, k)] * x[(k, 0)]).sum::<f64>() + d
}

fn poly(c: &[f64], s: f64) -> f64 {
    c.iter().fold(0.0, |acc, &v| acc * s + v)
}

#[test]
fn transfer_function_realisation_reproduces_the_rational_function() {
    let cases: [(&[f64], &[f64]); 5] = [
        (&[1.0, 3.0], &[1.0, 3.0, 2.0]),
        (&[2.0, 0.0, 1.0], &[4.0, 1.0, 2.0]), // biproper: D = 0.5
        (&[0.0, 0.0, 5.0], &[1.0, 0.2, 3.0, 1.0]),
        (&[3.0], &[2.0]), // static gain, n = 0
        (&[1.0, -1.0, 0.5, 2.0], &[1.0, 2.0, 2.0, 1.0]),
    ];
    for (num, den) in cases {
        let tf = TransferFunction::new(num, den).unwrap();
        let p = ContinuousPlant::from_transfer_function(&tf);
        for &s in &[0.37, 1.9, -0.45, 5.5] {
            let want = poly(num, s) / poly(den, s);
            let got = eval_realisation(&p, s);
            assert!(
                (got - want).abs() < 1e-12 * want.abs().max(1.0),
                "{num:?}/{den:?} at {s}: {got} vs {want}"
            );
        }
    }
    assert!(matches!(
        TransferFunction::new(&[1.0, 0.0, 0.0], &[1.0, 1.0]),
        Err(CoreError::ImproperTransferFunction {
            num_degree: 2,
            den_degree: 1
        })
    ));
    assert!(matches!(
        TransferFunction::new(&[1.0], &[0.0, 0.0]),
        Err(CoreError::ZeroPolynomial {
            which: "denominator"
        })
    ));
    assert!(matches!(
        TransferFunction::new(&[], &[1.0]),
        Err(CoreError::ZeroPolynomial { which: "numerator" })
    ));
    assert!(matches!(
        TransferFunction::new(&[f64::NAN], &[1.0, 1.0]),
        Err(CoreError::NonFiniteCoefficient {
            which: "numerator",
            index: 0,
            ..
        })
    ));
    // Leading zeros are stripped: 0 s^2 + s + 1 over s + 2 is proper.
    let tf = TransferFunction::new(&[0.0, 1.0, 1.0], &[0.0, 2.0, 4.0]).unwrap();
    assert_eq!(tf.numerator(), &[0.5, 0.5]);
    assert_eq!(tf.denominator(), &[1.0, 2.0]);
}

#[test]
fn markov_parameters_are_the_impulse_response() {
    for seed in 0..20u64 {
        let mut rng = Rng::new(seed);
        let (m, r) = (1 + seed as usize % 2, 1 + (seed as usize / 2) % 2);
        let p = random_plant(&mut rng, 3, m, r, (seed % 3) as usize, 0.9, 0.1);
        let n = 15;
        let g = lifted_plant(&p, n);
        let h = markov_parameters(&p, n);
        for k in 0..r {
            // Unit impulse in input k at sample 0; y = -e with zero reference.
            let u1 = Mat::from_fn(n, r, |i, c| if i == 0 && c == k { 1.0 } else { 0.0 });
            let yd = Mat::<f64>::zeros(n, m);
            let gains = Gains::scalars(0.0, 0.0, 0.0, 0.0);
            let sim = simulate_time_domain(&Simulation {
                plant: &p,
                law: Law::PType,
                gains: &gains,
                lead: 0,
                reference: yd.as_ref(),
                initial_input: Some(u1.as_ref()),
                x0: None,
                trials: 1,
                e0: E0Convention::RepeatFirst,
            })
            .unwrap();
            for i in 0..n {
                for a in 0..m {
                    let y = -sim[0].e[(i, a)];
                    assert!((h[(i * m + a, k)] - y).abs() < 1e-13 * (1.0 + y.abs()));
                    assert_eq!(g[(i * m + a, k)], h[(i * m + a, k)]);
                    // Toeplitz: block (i, j) = h_(i-j); block row i, block column 1 is h_(i-1).
                    if i >= 1 {
                        assert_eq!(g[(i * m + a, r + k)], h[((i - 1) * m + a, k)]);
                    } else {
                        assert_eq!(g[(a, r + k)], 0.0);
                    }
                }
            }
        }
        // Free response: y(i) = C Ad^i x0 with u = 0.
        let x0: Vec<f64> = (0..p.n_states()).map(|_| rng.normal()).collect();
        let o = free_response(&p, n);
        let yd = Mat::<f64>::zeros(n, m);
        let gains = Gains::scalars(0.0, 0.0, 0.0, 0.0);
        let sim = simulate_time_domain(&Simulation {
            plant: &p,
            law: Law::PType,
            gains: &gains,
            lead: 0,
            reference: yd.as_ref(),
            initial_input: None,
            x0: Some(&x0),
            trials: 1,
            e0: E0Convention::RepeatFirst,
        })
        .unwrap();
        for i in 0..n {
            for a in 0..m {
                let y: f64 = (0..x0.len()).map(|k| o[(i * m + a, k)] * x0[k]).sum();
                assert!((y + sim[0].e[(i, a)]).abs() < 1e-12 * (1.0 + y.abs()));
            }
        }
    }
}

#[test]
fn relative_degree_is_detected() {
    for lead in 0..3 {
        for seed in 0..10u64 {
            let mut rng = Rng::new(seed + 100 * lead as u64);
            let p = random_plant(&mut rng, 3, 2, 2, lead, 0.8, 0.1);
            let k2 = Mat::<f64>::zeros(2, 2);
            let op = Operator::new(&p, 12, Lead::Auto, &k2).unwrap();
            assert_eq!(op.relative_degree(), Some(lead));
            assert_eq!(op.lead(), lead);
            let op = Operator::new(&p, 12, Lead::Fixed(1), &k2).unwrap();
            assert_eq!(op.lead(), 1);
            assert_eq!(op.relative_degree(), Some(lead));
        }
    }
}

#[test]
fn closed_loop_operators_match_a_dense_inverse() {
    // The Toeplitz forward substitution against an independent dense LU of I + G K2.
    let mut checked = 0;
    for seed in 0..60u64 {
        let mut rng = Rng::new(seed);
        let (m, r) = (1 + seed as usize % 2, 1 + (seed as usize / 2) % 2);
        let p = random_plant(&mut rng, 3, m, r, (seed % 3) as usize, 1.05, 0.1);
        let n = 25;
        let k2 = rng.mat(r, m, 0.4);
        let op = match Operator::new(&p, n, Lead::Auto, &k2) {
            Ok(op) => op,
            Err(CoreError::SingularFeedthrough { .. }) => continue,
            Err(e) => panic!("{e}"),
        };
        let g = lifted_plant(&p, n);
        let gk = Mat::from_fn(n * m, n * m, |i, j| {
            let mut s = if i == j { 1.0 } else { 0.0 };
            for c in 0..n * r {
                // (G K2_lifted)[i][j] with K2 block-diagonal.
                if c / r == j / m {
                    s += g[(i, c)] * k2[(c % r, j % m)];
                }
            }
            s
        });
        let t = op.t().to_owned();
        let s = op.s();
        // Backward error (always small): (I + G K2) T = G, (I + G K2) S = I.
        let res_t = max_abs(&(&(&gk * &t) - &g)) / (max_abs(&gk) * max_abs(&t) * (n * m) as f64);
        let id = Mat::<f64>::identity(n * m, n * m);
        let res_s = max_abs(&(&(&gk * &s) - &id)) / (max_abs(&gk) * max_abs(&s) * (n * m) as f64);
        assert!(
            res_t < 1e-15 && res_s < 1e-15,
            "seed {seed}: residuals {res_t:e} {res_s:e}"
        );
        // Forward error against the dense inverse where the closed loop is well conditioned
        // (an unstable closed loop makes S grow exponentially along the horizon, and then
        // any two methods differ in the leading digits).
        let inv = gk.partial_piv_lu().inverse();
        if max_abs(&inv) < 1e6 {
            checked += 1;
            let t_dense = &inv * &g;
            let dt_ = max_abs(&(&t - &t_dense)) / max_abs(&t_dense);
            let ds = max_abs(&(&s - &inv)) / max_abs(&inv);
            // Forward error ~ condition number x eps.
            let cond = max_abs(&gk) * max_abs(&inv) * (n * m) as f64;
            let tol = 1e-15 * cond.max(1.0);
            assert!(
                dt_ < tol && ds < tol,
                "seed {seed}: T {dt_:e}, S {ds:e}, tol {tol:e}"
            );
        }
        // Lower triangular: nothing above the block diagonal.
        for i in 0..n * m {
            for j in 0..n * r {
                if j / r > i / m {
                    assert_eq!(op.t()[(i, j)], 0.0);
                }
            }
        }
    }
    assert!(checked >= 30, "only {checked} well-conditioned cases");
}

#[test]
fn operator_errors_are_typed() {
    let p = DiscretePlant::from_rows(&[[0.5]], &[[1.0]], &[[1.0]], &[[1.0]], 0.1).unwrap();
    // I + D K2 = 1 - 1 = 0.
    let k2 = Mat::from_fn(1, 1, |_, _| -1.0);
    let e = Operator::new(&p, 10, Lead::Auto, &k2).unwrap_err();
    assert!(matches!(e, CoreError::SingularFeedthrough { .. }), "{e}");
    assert!(e.to_string().contains("ill-posed"));
    // Nearly singular beyond the documented limit.
    let k2 = Mat::from_fn(1, 1, |_, _| -1.0 + 1e-14);
    assert!(matches!(
        Operator::new(&p, 10, Lead::Auto, &k2),
        Err(CoreError::SingularFeedthrough { .. })
    ));
    // MIMO: D K2 = -diag(1, 0.5) + ... singular in one direction.
    let pm = DiscretePlant::from_rows(
        &[vec![0.5, 0.0], vec![0.0, 0.3]],
        &[vec![1.0, 0.0], vec![0.0, 1.0]],
        &[vec![1.0, 0.0], vec![0.0, 1.0]],
        &[vec![1.0, 2.0], vec![2.0, 4.0]],
        0.1,
    )
    .unwrap();
    let k2 = mat_from_rows("K2", &[[-1.0, 0.0], [0.0, 0.0]]).unwrap();
    // I + D K2 = [[0, 0], [-2, 1]]: singular.
    assert!(matches!(
        Operator::new(&pm, 10, Lead::Auto, &k2),
        Err(CoreError::SingularFeedthrough { .. })
    ));
    let bad = Mat::<f64>::zeros(2, 1);
    assert!(matches!(
        Operator::new(&p, 10, Lead::Auto, &bad),
        Err(CoreError::GainShape {
            gain: "K2",
            rows: 2,
            cols: 1,
            ..
        })
    ));
    let zero = Mat::<f64>::zeros(1, 1);
    assert!(matches!(
        Operator::new(&p, 3, Lead::Fixed(3), &zero),
        Err(CoreError::HorizonTooShort {
            n_samples: 3,
            lead: 3
        })
    ));
    let decoupled = DiscretePlant::from_rows(&[[0.5]], &[[0.0]], &[[1.0]], &[[0.0]], 0.1).unwrap();
    assert!(matches!(
        Operator::new(&decoupled, 5, Lead::Auto, &zero),
        Err(CoreError::NoInputOutputCoupling { .. })
    ));
    // Lead 2 plant on 2 samples: the relative degree does not fit.
    let lead2 = DiscretePlant::from_rows(
        &[vec![0.0, 1.0], vec![0.0, 0.0]],
        &[vec![0.0], vec![1.0]],
        &[vec![1.0, 0.0]],
        &[vec![0.0]],
        0.1,
    )
    .unwrap();
    assert_eq!(
        Operator::new(&lead2, 4, Lead::Auto, &zero).unwrap().lead(),
        2
    );
    assert!(matches!(
        Operator::new(&lead2, 2, Lead::Auto, &zero),
        Err(CoreError::NoInputOutputCoupling { .. })
    ));
}

#[test]
fn gains_normalise_with_checks() {
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.05), 1, 1)
        .unwrap();
    assert!((law.k1[(0, 0)] - (0.3 - 0.1 + 0.05)).abs() < 1e-16);
    assert!((law.k1_paper[(0, 0)] - (0.3 + 0.1 + 0.05)).abs() < 1e-16);
    assert!((law.k2[(0, 0)] - 0.15).abs() < 1e-16);
    assert_eq!(law.ld1[(0, 0)], 0.1);
    let old = Law::OpenLoopDifference
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.05), 1, 1)
        .unwrap();
    assert_eq!(old.k2[(0, 0)], 0.0);
    assert!((old.k1[(0, 0)] - 0.2).abs() < 1e-16);
    let p = Law::PType
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.05), 2, 2)
        .unwrap();
    assert_eq!(p.k1[(1, 1)], 0.3);
    assert_eq!(p.k1[(0, 1)], 0.0);
    assert_eq!(p.ld1[(0, 0)], 0.0);
    let pd = Law::PdType
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.05), 1, 1)
        .unwrap();
    assert_eq!(pd.kd.as_ref().unwrap()[(0, 0)], 0.1);
    // Scalars need r = m (zero excepted).
    let e = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.0, 0.0, 0.0), 2, 1)
        .unwrap_err();
    assert_eq!(
        e,
        CoreError::ScalarGainNonSquare {
            gain: "Lp1",
            inputs: 1,
            outputs: 2
        }
    );
    let g = Gains {
        lp1: Gain::Matrix(Mat::zeros(2, 2)),
        ..Gains::scalars(0.0, 0.0, 0.0, 0.0)
    };
    assert!(matches!(
        Law::Fast.normalise(&g, 2, 1),
        Err(CoreError::GainShape {
            gain: "Lp1",
            expected_rows: 1,
            expected_cols: 2,
            ..
        })
    ));
    assert!(matches!(
        Law::Fast.normalise(&Gains::scalars(f64::NAN, 0.0, 0.0, 0.0), 1, 1),
        Err(CoreError::NonFiniteGain { .. })
    ));
}

/// `structural_states` against the textbook pattern test: state j is structurally reachable
/// iff entry j of |B| + |A| |B| + ... + |A|^(n-1) |B| is nonzero, structurally observable iff
/// column j of |C| + |C| |A| + ... + |C| |A|^(n-1) is, with 0/1 matrices of the nonzero
/// patterns (no cancellation), over random sparse patterns.
#[test]
fn structural_states_match_the_pattern_powers() {
    let mut rng = Rng::new(11);
    let mut dropped = 0;
    for _ in 0..400 {
        let n = 1 + rng.below(6);
        let (m, r) = (1 + rng.below(2), 1 + rng.below(2));
        let density = rng.uniform(0.05, 0.6);
        let mut pattern = |rows: usize, cols: usize| {
            Mat::from_fn(rows, cols, |_, _| {
                if rng.uniform(0.0, 1.0) < density {
                    1.0
                } else {
                    0.0
                }
            })
        };
        let (a, b, c) = (pattern(n, n), pattern(n, r), pattern(m, n));
        // Power sums by repeated products of 0/1 matrices (entries stay small: n <= 6).
        let (mut reach, mut term) = (b.clone(), b.clone());
        let (mut obs, mut oterm) = (c.clone(), c.clone());
        for _ in 1..n {
            term = &a * &term;
            reach += &term;
            oterm = &oterm * &a;
            obs += &oterm;
        }
        let want: Vec<usize> = (0..n)
            .filter(|&j| (0..r).any(|k| reach[(j, k)] != 0.0) && (0..m).any(|l| obs[(l, j)] != 0.0))
            .collect();
        let got = structural_states(
            n,
            r,
            m,
            |i, j| a[(i, j)],
            |i, j| b[(i, j)],
            |i, j| c[(i, j)],
        );
        assert_eq!(got, want, "A = {a:?}, B = {b:?}, C = {c:?}");
        dropped += n - got.len();
    }
    // The random patterns exercise dropping (not only the all-kept case).
    assert!(dropped > 100, "only {dropped} states dropped");
}
