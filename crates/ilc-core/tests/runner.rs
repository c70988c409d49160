//! The one-job runner: batch = single, stop rules, termination reasons, signals, perturbations.

mod common;

use common::*;
use faer::{Mat, Par};
use ilc_core::*;

fn e3() -> (DiscretePlant, usize) {
    let p = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(0.02)
    .unwrap();
    (p, samples_for_horizon(2.0, 0.02).unwrap())
}

fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-10 * a.abs().max(b.abs()) || (a.is_nan() && b.is_nan())
}

#[test]
fn batch_equals_single_jobs() {
    let (plant, n) = e3();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.02 * i as f64).sin());
    let u1 = Mat::from_fn(n, 1, |i, _| 0.1 * (i as f64).cos());
    // K2 = Lp2 - Ld2 = 0.1 for every job; the other gains, laws, stop rules and seeds vary.
    let mut laws = Vec::new();
    let mut settings = Vec::new();
    for j in 0..24 {
        let lp1 = -0.2 + 0.15 * j as f64; // up to 3.25: the large ones diverge
        let ld1 = 0.02 * (j % 5) as f64;
        let law = [Law::Fast, Law::Fast, Law::OpenLoopDifference, Law::PType][j % 4];
        let (lp2, ld2) = if law == Law::Fast {
            (0.2 + 0.01 * j as f64, 0.1 + 0.01 * j as f64)
        } else {
            (0.0, 0.0)
        };
        laws.push(
            law.normalise(&Gains::scalars(lp1, ld1, lp2, ld2), 1, 1)
                .unwrap(),
        );
        settings.push(RunSettings {
            max_trials: 10 + 3 * j,
            tolerance: [1e-3, 1e-6, 0.0][j % 3],
            divergence_threshold: if j % 2 == 0 { 1e6 } else { f64::INFINITY },
            recorded_norms: vec![Norm::Lp(1.0), Norm::Lp(2.0), Norm::Sup, Norm::Lambda(3.0)],
            record_signals_trials: vec![1, 5, 9],
            e0: if j % 3 == 1 {
                E0Convention::Zero
            } else {
                E0Convention::RepeatFirst
            },
            perturbation: if j % 6 == 5 {
                Perturbation {
                    x0_sigma: 0.01,
                    noise_sigma: 1e-3,
                }
            } else {
                Perturbation::default()
            },
            continuous_integrals: j % 4 == 0,
            ..RunSettings::default()
        });
    }
    // The Fast jobs have K2 = 0.1; the others K2 = 0: two operators.
    for k2 in [0.1, 0.0] {
        // K2 of the fast jobs differ from 0.1 in the last bits (0.2 + 0.01 j - (0.1 + 0.01 j)).
        let idx: Vec<usize> = (0..24)
            .filter(|&j| (laws[j].k2[(0, 0)] - k2).abs() < 1e-14)
            .collect();
        assert!(idx.len() >= 6);
        let op = Operator::new(&plant, n, Lead::Auto, &laws[idx[0]].k2).unwrap();
        let jobs: Vec<JobInput<'_>> = idx
            .iter()
            .map(|&j| JobInput {
                reference: yd.as_ref(),
                initial_input: Some(u1.as_ref()),
                x0: None,
                law: &laws[j],
                settings: &settings[j],
                seed: 1000 + j as u64,
            })
            .collect();
        let batch = run_batch(&op, &jobs, Par::Seq);
        assert_eq!(batch.len(), jobs.len());
        let mut terminations = std::collections::BTreeSet::new();
        for (job, b) in jobs.iter().zip(&batch) {
            let s = run_job(&op, job);
            terminations.insert(s.termination.code());
            assert_eq!(s.termination, b.termination);
            assert_eq!(s.trials_run, b.trials_run);
            assert_eq!(s.trials_to_tol, b.trials_to_tol);
            assert_eq!(s.diverged_at, b.diverged_at);
            assert!(
                !matches!(s.termination, Termination::InvalidInput(_)),
                "{:?}",
                s.termination
            );
            assert_eq!(s.bounds, b.bounds);
            assert_eq!(s.kernel, "dense-lifted");
            for (cs, cb) in s.curves.iter().zip(&b.curves) {
                assert_eq!(cs.len(), cb.len());
                // Round-off relative to the largest error of the run (GEMM blocking differs
                // between one column and many).
                let scale = cs
                    .iter()
                    .cloned()
                    .filter(|v| v.is_finite())
                    .fold(0.0, f64::max);
                for (x, y) in cs.iter().zip(cb) {
                    assert!(
                        close(*x, *y) || (x - y).abs() <= 1e-12 * scale,
                        "{x} vs {y} (scale {scale})"
                    );
                }
            }
            for (ss, sb) in s.signals.iter().zip(&b.signals) {
                assert_eq!(ss.trial, sb.trial);
                assert!(
                    max_abs(&(&ss.e - &sb.e))
                        <= 1e-12 * s.curves[2].iter().cloned().fold(0.0, f64::max)
                );
            }
            assert_eq!(s.violations, b.violations);
        }
        if k2 != 0.0 {
            // The batch really mixed outcomes (jobs left the batch at different trials).
            assert!(terminations.len() >= 3, "{terminations:?}");
        }
    }
}

#[test]
fn termination_reasons() {
    let (plant, n) = e3();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.02 * i as f64).sin());
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    let run = |law: &NormalisedLaw, s: RunSettings| {
        run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law,
                settings: &s,
                seed: 3,
            },
        )
    };
    // Tolerance: stops at the first trial within tolerance.
    let out = run(
        &law,
        RunSettings {
            max_trials: 200,
            tolerance: 1e-6,
            tolerance_norm: Norm::Lp(2.0),
            ..RunSettings::default()
        },
    );
    let t = out.trials_to_tol.unwrap();
    assert_eq!(out.termination, Termination::ToleranceReached { trial: t });
    assert_eq!(out.trials_run, t);
    // Signals requested for trials after the stop are not returned (they never ran).
    let out_sig = run(
        &law,
        RunSettings {
            max_trials: 200,
            tolerance: 1e-6,
            tolerance_norm: Norm::Lp(2.0),
            record_signals_trials: vec![1, t, t + 1, 150],
            ..RunSettings::default()
        },
    );
    let recorded: Vec<usize> = out_sig.signals.iter().map(|s| s.trial).collect();
    assert_eq!(recorded, vec![1, t], "only trials that ran keep signals");
    assert!(out.converged && !out.diverged);
    let l2 = out.norms.iter().position(|n| *n == Norm::Lp(2.0)).unwrap();
    assert!(out.curves[l2][t - 1] <= 1e-6 && out.curves[l2][t - 2] > 1e-6);
    assert_eq!(out.final_norms[l2], out.curves[l2][t - 1]);
    // Without stopping: the run goes on and still records when the tolerance was met.
    let out2 = run(
        &law,
        RunSettings {
            max_trials: 200,
            tolerance: 1e-6,
            stop_at_tolerance: false,
            ..RunSettings::default()
        },
    );
    assert_eq!(out2.termination, Termination::MaxTrials);
    assert_eq!(out2.trials_run, 200);
    assert_eq!(out2.trials_to_tol, Some(t));
    assert!(out2.best_norms[l2] <= out2.curves[l2][t - 1]);
    // Max trials.
    let out = run(
        &law,
        RunSettings {
            max_trials: 3,
            tolerance: 0.0,
            ..RunSettings::default()
        },
    );
    assert_eq!(out.termination, Termination::MaxTrials);
    assert_eq!(out.trials_run, 3);
    assert!(out.curves.iter().all(|c| c.len() == 3));
    assert!(!out.converged && out.trials_to_tol.is_none());
    // Divergence above the threshold: P-type with a gain that makes |1 - D K1| > 1.
    let wild = Law::PType
        .normalise(&Gains::scalars(3.5, 0.0, 0.0, 0.0), 1, 1)
        .unwrap();
    let op0 = Operator::new(&plant, n, Lead::Auto, &wild.k2).unwrap();
    assert!(op0.bounds(&wild).spectral_radius > 1.0);
    let s = RunSettings {
        max_trials: 10_000,
        divergence_threshold: 1e8,
        ..RunSettings::default()
    };
    let out = run_job(
        &op0,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &wild,
            settings: &s,
            seed: 0,
        },
    );
    assert!(
        matches!(out.termination, Termination::DivergedThreshold { .. }),
        "{:?}",
        out.termination
    );
    assert!(out.diverged && out.diverged_at == Some(out.trials_run));
    let sup = out.norms.iter().position(|n| *n == Norm::Sup).unwrap();
    assert!(
        out.curves[sup][out.trials_run - 1] > 1e8 && out.curves[sup][out.trials_run - 2] <= 1e8
    );
    // Non-finite: no threshold, so it runs into overflow.
    let s = RunSettings {
        max_trials: 100_000,
        divergence_threshold: f64::INFINITY,
        ..RunSettings::default()
    };
    let out = run_job(
        &op0,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &wild,
            settings: &s,
            seed: 0,
        },
    );
    assert!(
        matches!(out.termination, Termination::DivergedNonFinite { .. }),
        "{:?}",
        out.termination
    );
    assert!(out.diverged);
    assert_eq!(out.termination.code(), "diverged_non_finite");
}

#[test]
fn invalid_inputs_are_typed_outcomes() {
    let (plant, n) = e3();
    let yd = Mat::from_fn(n, 1, |i, _| i as f64);
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &law.k2).unwrap();
    let s = RunSettings::default();
    let short = Mat::<f64>::zeros(n - 1, 1);
    let out = run_job(
        &op,
        &JobInput {
            reference: short.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &s,
            seed: 0,
        },
    );
    match &out.termination {
        Termination::InvalidInput(CoreError::ShapeMismatch {
            matrix: "reference",
            rows,
            expected_rows,
            ..
        }) => {
            assert_eq!((*rows, *expected_rows), (n - 1, n));
        }
        t => panic!("{t:?}"),
    }
    assert_eq!(out.trials_run, 0);
    assert!(out.bounds.rho_bar.is_nan());
    // K2 mismatch between job and operator.
    let other = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.3, 0.1), 1, 1)
        .unwrap();
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &other,
            settings: &s,
            seed: 0,
        },
    );
    assert!(matches!(
        out.termination,
        Termination::InvalidInput(CoreError::FeedbackGainMismatch { .. })
    ));
    // x0 of the wrong length, non-finite reference, bad settings.
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: Some(&[1.0]),
            law: &law,
            settings: &s,
            seed: 0,
        },
    );
    assert!(matches!(
        out.termination,
        Termination::InvalidInput(CoreError::ShapeMismatch { matrix: "x0", .. })
    ));
    let mut bad = yd.clone();
    bad[(3, 0)] = f64::NAN;
    let out = run_job(
        &op,
        &JobInput {
            reference: bad.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &s,
            seed: 0,
        },
    );
    assert!(matches!(
        out.termination,
        Termination::InvalidInput(CoreError::NonFinite {
            matrix: "reference",
            row: 3,
            ..
        })
    ));
    for (s, field) in [
        (
            RunSettings {
                max_trials: 0,
                ..RunSettings::default()
            },
            "max_trials",
        ),
        (
            RunSettings {
                tolerance: -1.0,
                ..RunSettings::default()
            },
            "tolerance",
        ),
        (
            RunSettings {
                divergence_threshold: 0.0,
                ..RunSettings::default()
            },
            "divergence_threshold",
        ),
        (
            RunSettings {
                perturbation: Perturbation {
                    x0_sigma: -1.0,
                    noise_sigma: 0.0,
                },
                ..RunSettings::default()
            },
            "perturbation.x0_sigma",
        ),
    ] {
        let out = run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &law,
                settings: &s,
                seed: 0,
            },
        );
        assert!(
            matches!(&out.termination, Termination::InvalidInput(CoreError::InvalidSetting { field: f, .. }) if *f == field)
        );
    }
    let s = RunSettings {
        recorded_norms: vec![Norm::Lp(0.5)],
        ..RunSettings::default()
    };
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &s,
            seed: 0,
        },
    );
    assert!(matches!(
        out.termination,
        Termination::InvalidInput(CoreError::InvalidNorm { .. })
    ));
    // A singular feedthrough never gets an operator; the engine reports it with `rejected`.
    let singular = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, -1.0, 0.0), 1, 1)
        .unwrap();
    let err = Operator::new(&plant, n, Lead::Auto, &singular.k2).unwrap_err();
    let out = JobOutcome::rejected(Termination::IllPosed(err), Kernel::DenseLifted.name());
    assert_eq!(out.termination.code(), "ill_posed");
}

#[test]
fn signals_first_trial_and_e0_conventions() {
    let (plant, n) = e3();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.02 * i as f64).sin());
    let u1 = Mat::from_fn(n, 1, |i, _| 0.2 * (0.1 * i as f64).sin());
    let g = Gains::scalars(0.3, 0.1, 0.2, 0.1);
    let mut first: Option<Mat<f64>> = None;
    for law in [Law::Fast, Law::OpenLoopDifference, Law::PType, Law::PdType] {
        let nl = law.normalise(&g, 1, 1).unwrap();
        let op = Operator::new(&plant, n, Lead::Auto, &nl.k2).unwrap();
        let s = RunSettings {
            max_trials: 6,
            tolerance: 0.0,
            record_signals_trials: vec![1, 3, 99],
            ..RunSettings::default()
        };
        let out = run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: Some(u1.as_ref()),
                x0: None,
                law: &nl,
                settings: &s,
                seed: 0,
            },
        );
        assert_eq!(
            out.signals.iter().map(|s| s.trial).collect::<Vec<_>>(),
            vec![1, 3]
        );
        let t1 = &out.signals[0];
        assert_eq!(t1.u, u1, "trial 1 runs the initial input");
        assert!(max_abs(&(&(&t1.y + &t1.e) - &yd)) < 1e-15);
        // e_1 is the same for every law.
        match &first {
            None => first = Some(t1.e.clone()),
            Some(e) => assert!(max_abs(&(e - &t1.e)) < 1e-13),
        }
    }
    // e_0 := e_1 versus e_0 := 0 differ from trial 2 on (only through Ld1).
    let nl = Law::Fast.normalise(&g, 1, 1).unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &nl.k2).unwrap();
    let curves = |e0| {
        let s = RunSettings {
            max_trials: 4,
            tolerance: 0.0,
            e0,
            ..RunSettings::default()
        };
        run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &nl,
                settings: &s,
                seed: 0,
            },
        )
        .curves[1]
            .clone()
    };
    let (a, b) = (
        curves(E0Convention::RepeatFirst),
        curves(E0Convention::Zero),
    );
    assert_eq!(a[0], b[0]);
    assert!((a[1] - b[1]).abs() > 1e-6 * a[1]);
}

#[test]
fn perturbations_are_seeded_and_honest() {
    let (plant, n) = e3();
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 0.02 * i as f64).sin());
    let nl = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &nl.k2).unwrap();
    let run = |p: Perturbation, seed: u64| {
        let s = RunSettings {
            max_trials: 30,
            tolerance: 0.0,
            perturbation: p,
            record_signals_trials: vec![1, 2],
            ..RunSettings::default()
        };
        run_job(
            &op,
            &JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &nl,
                settings: &s,
                seed,
            },
        )
    };
    let noisy = Perturbation {
        x0_sigma: 0.0,
        noise_sigma: 1e-3,
    };
    let a = run(noisy, 42);
    let b = run(noisy, 42);
    let c = run(noisy, 43);
    let clean = run(Perturbation::default(), 42);
    assert_eq!(a, b, "same seed, same outcome");
    assert_ne!(a.curves, c.curves);
    // Trial 1 is open loop: measurement noise does not change the true error.
    assert!(max_abs(&(&a.signals[0].e - &clean.signals[0].e)) < 1e-14);
    // From trial 2 on the law sees the noise.
    assert!(max_abs(&(&a.signals[1].e - &clean.signals[1].e)) > 1e-6);
    // Noise floors the error near the noise level instead of rounding level.
    let l2 = 1;
    assert!(a.final_norms[l2] > 1e3 * clean.final_norms[l2]);
    assert!(!a.bound_check_applicable && clean.bound_check_applicable);
    // Initial-state error: the error cannot vanish on the initial interval.
    let x0p = Perturbation {
        x0_sigma: 0.1,
        noise_sigma: 0.0,
    };
    let d = run(x0p, 7);
    assert!(d.final_norms[l2] > 1e-6);
}

/// With D = 0 (E1, lead 1) the first sample is uncontrollable: it is reported separately and
/// the learning uses the one-sample lead.
#[test]
fn soft_robot_e1_runs_with_lead_one() {
    let plant = DiscretePlant::from_rows(
        &[vec![0.96, 0.18], vec![-0.36, 0.80]],
        &[vec![0.09], vec![0.91]],
        &[vec![1.0, 0.0]],
        &[vec![0.0]],
        0.02,
    )
    .unwrap();
    let n = samples_for_horizon(1.0, 0.02).unwrap();
    let deg = std::f64::consts::PI / 180.0;
    let yd = Mat::from_fn(n, 1, |i, _| {
        30.0 * deg * (std::f64::consts::TAU * 0.02 * i as f64).sin()
    });
    let nl = Law::Fast
        .normalise(&Gains::scalars(0.5, 0.01, 0.2, 0.002), 1, 1)
        .unwrap();
    let op = Operator::new(&plant, n, Lead::Auto, &nl.k2).unwrap();
    assert_eq!(op.lead(), 1);
    let s = RunSettings {
        max_trials: 30,
        tolerance: 0.0,
        ..RunSettings::default()
    };
    let out = run_job(
        &op,
        &JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &nl,
            settings: &s,
            seed: 0,
        },
    );
    assert_eq!(out.lead, 1);
    assert_eq!(out.uncontrollable_error_sup, 0.0); // yd(0) = 0 = free response
    assert!(out.bound_check_applicable);
    let c = &out.curves[1];
    eprintln!(
        "E1 fast law (published Ad/Bd, T = 1 s): L2 error at trials 1, 2, 3, 4, 6, 10, 20, 30: {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4}; spectral radius {:.4}; rho_bar {:.1}",
        c[0], c[1], c[2], c[3], c[5], c[9], c[19], c[29], out.spectral_radius, out.bounds.rho_bar
    );
    // lam = 1, D = 0: the roots of mu^2 - (1 - h_1 K1) mu + h_1 Ld1 = 0 with h_1 = C Bd = 0.09.
    let h1 = 0.09;
    let k1 = 0.5 - 0.01 + 0.002;
    let want = bounds::quadratic_max_root(1.0, 1.0 - h1 * k1, h1 * 0.01);
    assert!((out.spectral_radius - want).abs() < 1e-12);
}
