//! Norms: closed forms, limits, validation, names.

use ilc_core::norm::{lambda_norm, lp_norm, sup_norm};
use ilc_core::*;

#[test]
fn max_over_components_is_inside() {
    // Two samples of a 2-channel signal: a = [3, 2].
    let f = [1.0, -3.0, 2.0, 0.0];
    let dt = 0.5;
    assert_eq!(sup_norm(&f, 2), 3.0);
    assert!((Norm::Lp(1.0).eval(&f, 2, dt) - 2.5).abs() < 1e-15);
    assert!((Norm::Lp(2.0).eval(&f, 2, dt) - (13.0f64 * 0.5).sqrt()).abs() < 1e-15);
    let p = 3.5;
    let want = ((3.0f64.powf(p) + 2.0f64.powf(p)) * dt).powf(1.0 / p);
    assert!((Norm::Lp(p).eval(&f, 2, dt) - want).abs() < 1e-14 * want);
    // Not the max of per-channel norms, not a sum over components.
    let per_channel_max = (1.0f64 * 1.0 + 2.0 * 2.0).sqrt().max(3.0f64) * dt.sqrt();
    assert!((Norm::Lp(2.0).eval(&f, 2, dt) - per_channel_max).abs() > 1e-3);
}

#[test]
fn constant_signal_closed_forms() {
    let n = 101;
    let dt = 0.02;
    let f = vec![-2.5; n];
    for &p in &[1.0, 1.5, 2.0, 3.5, 7.0, 40.0] {
        let want = 2.5 * (n as f64 * dt).powf(1.0 / p);
        assert!(
            (lp_norm(&f, 1, dt, p) - want).abs() < 1e-13 * want,
            "p = {p}"
        );
    }
    assert_eq!(Norm::Sup.eval(&f, 1, dt), 2.5);
    assert_eq!(Norm::Lp(f64::INFINITY).eval(&f, 1, dt), 2.5);
    // lambda norm of e^t: e^((1 - lambda) t) peaks at t = 0 for lambda > 1, at T for lambda < 1.
    let g: Vec<f64> = (0..n).map(|i| (i as f64 * dt).exp()).collect();
    assert!((lambda_norm(&g, 1, dt, 2.0) - 1.0).abs() < 1e-15);
    let t_end = (n - 1) as f64 * dt;
    assert!((lambda_norm(&g, 1, dt, 0.5) - (0.5 * t_end).exp()).abs() < 1e-13);
}

#[test]
fn p_to_infinity_tends_to_sup() {
    let f: Vec<f64> = (0..200)
        .map(|i| ((i as f64) * 0.37).sin() * (1.0 + i as f64 / 100.0))
        .collect();
    let dt = 0.01;
    let sup = sup_norm(&f, 1);
    let mut prev_gap = f64::INFINITY;
    for &p in &[10.0, 100.0, 1e3, 1e4, 1e6] {
        let v = lp_norm(&f, 1, dt, p);
        let gap = (v - sup).abs() / sup;
        assert!(gap < prev_gap, "p = {p}: gap {gap} not shrinking");
        prev_gap = gap;
    }
    assert!(prev_gap < 1e-4);
    // No overflow for huge values and large p.
    let big = [1e300, 5e299, 1e-300];
    let v = lp_norm(&big, 1, 1.0, 50.0);
    assert!((1e300..1.1e300).contains(&v));
}

#[test]
fn sin_5t_l2_norm_tends_to_closed_form() {
    let want = (1.0 - f64::sin(20.0) / 20.0).sqrt();
    let mut prev = f64::INFINITY;
    for &dt in &[0.1, 0.01, 0.001, 1e-4] {
        let n = samples_for_horizon(2.0, dt).unwrap();
        let f: Vec<f64> = (0..n).map(|i| (5.0 * i as f64 * dt).sin()).collect();
        let err = (Norm::Lp(2.0).eval(&f, 1, dt) - want).abs();
        assert!(err < prev, "dt = {dt}: error {err} not decreasing");
        prev = err;
    }
    assert!(prev < 1e-3, "{prev}");
}

#[test]
fn non_finite_samples_propagate() {
    assert!(Norm::Lp(2.0).eval(&[1.0, f64::NAN], 1, 0.1).is_nan());
    assert!(Norm::Sup.eval(&[1.0, f64::INFINITY], 1, 0.1).is_infinite());
    assert!(Norm::Lambda(1.0).eval(&[f64::NAN, 1.0], 1, 0.1).is_nan());
    assert_eq!(Norm::Lp(3.0).eval(&[0.0, 0.0], 1, 0.1), 0.0);
}

#[test]
fn validation() {
    assert!(Norm::Lp(1.0).validate().is_ok());
    assert!(Norm::Lp(f64::INFINITY).validate().is_ok());
    assert!(matches!(
        Norm::Lp(0.5).validate(),
        Err(CoreError::InvalidNorm { what: "p", .. })
    ));
    assert!(Norm::Lp(f64::NAN).validate().is_err());
    assert!(matches!(
        Norm::Lambda(0.0).validate(),
        Err(CoreError::InvalidNorm { what: "lambda", .. })
    ));
    assert!(Norm::Lambda(-1.0).validate().is_err());
    assert!(Norm::Lambda(f64::INFINITY).validate().is_err());
}
