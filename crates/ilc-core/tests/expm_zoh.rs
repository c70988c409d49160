//! Matrix exponential and zero-order hold: closed forms, an independent double-double
//! Taylor reference, and the soft-robot model E1.

mod common;

use common::Rng;
use faer::Mat;
use ilc_core::*;

fn rel_err(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut num = 0.0_f64;
    let mut den = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            num += (a[(i, j)] - b[(i, j)]).powi(2);
            den += b[(i, j)].powi(2);
        }
    }
    (num / den).sqrt()
}

#[test]
fn scalar_closed_form() {
    for &a in &[
        -30.0, -5.0, -1.0, -1e-10, 0.0, 1e-10, 0.5, 1.0, 3.0, 20.0, 200.0,
    ] {
        let e = expm(Mat::from_fn(1, 1, |_, _| a).as_ref()).unwrap();
        let want = f64::exp(a);
        // Scaling and squaring of a scalar loses ~one ulp per squaring (3 for a = -30).
        assert!(
            (e[(0, 0)] - want).abs() <= 2e-14 * want,
            "exp({a}) = {} vs {want}",
            e[(0, 0)]
        );
    }
}

#[test]
fn nilpotent_closed_form() {
    for &(a, b, c) in &[(1.0, 2.0, 3.0), (-7.5, 0.25, 11.0), (100.0, -50.0, 0.01)] {
        let n = mat_from_rows("N", &[[0.0, a, b], [0.0, 0.0, c], [0.0, 0.0, 0.0]]).unwrap();
        let e = expm(n.as_ref()).unwrap();
        // e^N = I + N + N^2/2 exactly, N^2 = [[0,0,a c],[0,0,0],[0,0,0]].
        let want = mat_from_rows(
            "E",
            &[[1.0, a, b + a * c / 2.0], [0.0, 1.0, c], [0.0, 0.0, 1.0]],
        )
        .unwrap();
        assert!(rel_err(&e, &want) < 1e-14, "{:?}", e);
    }
    // Jordan block of size 4 with eigenvalue l: e^l * sum N^k / k!.
    let l = -0.7;
    let j = Mat::from_fn(4, 4, |i, k| {
        if i == k {
            l
        } else if k == i + 1 {
            1.0
        } else {
            0.0
        }
    });
    let e = expm(j.as_ref()).unwrap();
    let fact = [1.0, 1.0, 2.0, 6.0];
    let want = Mat::from_fn(
        4,
        4,
        |i, k| if k >= i { l.exp() / fact[k - i] } else { 0.0 },
    );
    assert!(rel_err(&e, &want) < 1e-14);
}

#[test]
fn rotation_closed_form() {
    for &wt in &[1e-6, 0.3, 1.0, 3.0, 10.0, 50.0] {
        let a = mat_from_rows("A", &[[0.0, -wt], [wt, 0.0]]).unwrap();
        let e = expm(a.as_ref()).unwrap();
        let (s, c) = f64::sin_cos(wt);
        let want = mat_from_rows("R", &[[c, -s], [s, c]]).unwrap();
        // Squaring a rotation s times loses about s ulps; 1e-13 absolute at wt = 50.
        assert!(rel_err(&e, &want) < 1e-13, "wt = {wt}: {:?}", e);
    }
}

/// Double-double numbers (Dekker/Knuth error-free transformations), ~32 digits.
#[derive(Clone, Copy, Debug)]
struct Dd(f64, f64);

impl Dd {
    fn from(x: f64) -> Self {
        Dd(x, 0.0)
    }
    fn add(self, o: Dd) -> Dd {
        let s = self.0 + o.0;
        let bb = s - self.0;
        let err = (self.0 - (s - bb)) + (o.0 - bb);
        let lo = err + self.1 + o.1;
        let hi = s + lo;
        Dd(hi, lo - (hi - s))
    }
    fn mul(self, o: Dd) -> Dd {
        let p = self.0 * o.0;
        let err = self.0.mul_add(o.0, -p);
        let lo = err + self.0 * o.1 + self.1 * o.0;
        let hi = p + lo;
        Dd(hi, lo - (hi - p))
    }
}

fn dd_matmul(a: &[Vec<Dd>], b: &[Vec<Dd>]) -> Vec<Vec<Dd>> {
    let n = a.len();
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| (0..n).fold(Dd::from(0.0), |s, k| s.add(a[i][k].mul(b[k][j]))))
                .collect()
        })
        .collect()
}

/// exp(A) by Taylor series in double-double on A / 2^s (||A/2^s||_1 <= 1/4, 40 terms),
/// then s squarings in double-double. An independent reference, not used by the crate.
fn expm_dd_taylor(a: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    let norm = (0..n)
        .map(|j| (0..n).map(|i| a[(i, j)].abs()).sum::<f64>())
        .fold(0.0, f64::max);
    let mut s = 0;
    while norm / 2f64.powi(s) > 0.25 {
        s += 1;
    }
    let scale = 2f64.powi(-s); // exact power of two
    let x: Vec<Vec<Dd>> = (0..n)
        .map(|i| (0..n).map(|j| Dd::from(a[(i, j)] * scale)).collect())
        .collect();
    let id = |i: usize, j: usize| Dd::from(if i == j { 1.0 } else { 0.0 });
    let mut sum: Vec<Vec<Dd>> = (0..n).map(|i| (0..n).map(|j| id(i, j)).collect()).collect();
    let mut term = sum.clone();
    for k in 1..=40 {
        term = dd_matmul(&term, &x);
        // term /= k, in double-double: multiply by 1/k with its rounding error corrected.
        let inv = 1.0 / k as f64;
        let inv_lo = (1.0 - inv * k as f64) / k as f64;
        let invk = Dd(inv, inv_lo);
        for row in term.iter_mut() {
            for v in row.iter_mut() {
                *v = v.mul(invk);
            }
        }
        for i in 0..n {
            for j in 0..n {
                sum[i][j] = sum[i][j].add(term[i][j]);
            }
        }
    }
    for _ in 0..s {
        sum = dd_matmul(&sum, &sum);
    }
    Mat::from_fn(n, n, |i, j| sum[i][j].0 + sum[i][j].1)
}

#[test]
fn agrees_with_double_double_taylor_to_1e12() {
    let mut rng = Rng::new(2024);
    let mut worst = 0.0_f64;
    for case in 0..200 {
        let n = 1 + case % 6;
        // Norms from 1e-3 to ~30, non-normal, both stable and unstable.
        let scale = 10f64.powf(rng.uniform(-3.0, 1.2)) / (n as f64).sqrt();
        let a = rng.mat(n, n, scale);
        let e = expm(a.as_ref()).unwrap();
        let want = expm_dd_taylor(&a);
        let err = rel_err(&e, &want);
        worst = worst.max(err);
        assert!(
            err < 1e-12,
            "case {case} (n = {n}, scale {scale}): relative error {err:e}"
        );
    }
    eprintln!("expm vs double-double Taylor: worst relative error {worst:e}");
}

#[test]
fn symmetric_matrix_agrees_with_eigen_decomposition() {
    // A = Q diag(l) Q^T with a Householder Q = I - 2 v v^T / (v^T v); e^A = Q diag(e^l) Q^T.
    let mut rng = Rng::new(7);
    for _ in 0..20 {
        let n = 4;
        let v: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let vv: f64 = v.iter().map(|x| x * x).sum();
        let q = Mat::from_fn(n, n, |i, j| {
            (if i == j { 1.0 } else { 0.0 }) - 2.0 * v[i] * v[j] / vv
        });
        let l: Vec<f64> = (0..n).map(|_| rng.uniform(-8.0, 3.0)).collect();
        let build = |f: &dyn Fn(f64) -> f64| {
            Mat::from_fn(n, n, |i, j| {
                (0..n).map(|k| q[(i, k)] * f(l[k]) * q[(j, k)]).sum::<f64>()
            })
        };
        let a = build(&|x| x);
        let want = build(&f64::exp);
        let e = expm(a.as_ref()).unwrap();
        assert!(rel_err(&e, &want) < 1e-12, "{:e}", rel_err(&e, &want));
    }
}

#[test]
fn expm_rejects_bad_input() {
    let ns = Mat::<f64>::zeros(2, 3);
    assert!(matches!(
        expm(ns.as_ref()),
        Err(CoreError::NotSquare {
            rows: 2,
            cols: 3,
            ..
        })
    ));
    let nan = Mat::from_fn(2, 2, |i, j| if i == 1 && j == 0 { f64::NAN } else { 0.0 });
    assert!(matches!(
        expm(nan.as_ref()),
        Err(CoreError::NonFinite { row: 1, col: 0, .. })
    ));
    let huge = Mat::from_fn(1, 1, |_, _| 1000.0);
    assert!(matches!(
        expm(huge.as_ref()),
        Err(CoreError::Numerical {
            routine: "expm",
            ..
        })
    ));
    assert_eq!(expm(Mat::<f64>::zeros(0, 0).as_ref()).unwrap().nrows(), 0);
}

#[test]
fn zoh_closed_forms() {
    // First order x' = a x + b u: Ad = e^(a dt), Bd = b (e^(a dt) - 1) / a.
    for &(a, b, dt) in &[(-2.0, 1.0, 0.01), (0.7, -3.0, 0.2), (-50.0, 2.0, 0.02)] {
        let p = ContinuousPlant::from_rows(&[[a]], &[[b]], &[[1.0]], &[[0.0]]).unwrap();
        let d = p.zoh(dt).unwrap();
        let ad = f64::exp(a * dt);
        let bd = b * f64::exp_m1(a * dt) / a;
        assert!((d.a()[(0, 0)] - ad).abs() < 1e-15 * ad.abs().max(1.0));
        assert!(
            (d.b()[(0, 0)] - bd).abs() < 1e-14 * bd.abs(),
            "{} vs {bd}",
            d.b()[(0, 0)]
        );
        assert_eq!(d.dt(), dt);
        assert!(d.continuous_source().is_some());
    }
    // Double integrator: Ad = [[1, dt], [0, 1]], Bd = [dt^2 / 2, dt].
    let dt = 0.125;
    let p = ContinuousPlant::from_rows(
        &[vec![0.0, 1.0], vec![0.0, 0.0]],
        &[vec![0.0], vec![1.0]],
        &[vec![1.0, 0.0]],
        &[vec![0.0]],
    )
    .unwrap();
    let d = p.zoh(dt).unwrap();
    let want_a = mat_from_rows("Ad", &[[1.0, dt], [0.0, 1.0]]).unwrap();
    let want_b = mat_from_rows("Bd", &[[dt * dt / 2.0], [dt]]).unwrap();
    assert!(rel_err(&d.a().to_owned(), &want_a) < 1e-15);
    assert!(rel_err(&d.b().to_owned(), &want_b) < 1e-15);
    // Bad steps are typed errors.
    assert!(matches!(p.zoh(0.0), Err(CoreError::InvalidDt { .. })));
    assert!(matches!(p.zoh(f64::NAN), Err(CoreError::InvalidDt { .. })));
}

/// E1: the ZOH of G(s) = k w0^2 / (s^2 + 2 delta w0 s + w0^2) at dt = 0.02 reproduces the
/// published Ad = [[0.96, 0.18], [-0.36, 0.80]], Bd = [0.09, 0.91], C = [1, 0] up to a
/// diagonal state scaling S and an input scaling beta, to the two printed digits.
#[test]
fn soft_robot_e1_up_to_diagonal_scaling() {
    let (k, w0, delta, dt) = (7.91, 14.14, 0.31, 0.02);
    let kk = k * w0 * w0;
    let tf = TransferFunction::new(&[kk], &[1.0, 2.0 * delta * w0, w0 * w0]).unwrap();
    let d = ContinuousPlant::from_transfer_function(&tf)
        .zoh(dt)
        .unwrap();
    // Realisation states are (alpha / K, alpha' / K), C = [K, 0].
    assert_eq!(d.c()[(0, 0)], kk);
    assert_eq!(d.c()[(0, 1)], 0.0);
    let (a, b) = (d.a(), d.b());
    let round2 = |x: f64| (x * 100.0).round() / 100.0;
    // Diagonal entries are invariant under diagonal scaling: they must round as printed.
    assert_eq!(round2(a[(0, 0)]), 0.96);
    assert_eq!(round2(a[(1, 1)]), 0.80);
    // C_pub = C S^-1 = [1, 0] fixes s1 = K. With rho = s2 / s1 and gamma = s1 beta:
    // (S Ad S^-1)_12 = Ad12 / rho, (S Ad S^-1)_21 = rho Ad21, S Bd beta = (gamma Bd1, gamma rho Bd2).
    // Feasible rho from the two printed off-diagonal entries (each +-0.005):
    let interval = |lo: f64, hi: f64| (lo.min(hi), lo.max(hi));
    let r12 = interval(a[(0, 1)] / 0.185, a[(0, 1)] / 0.175);
    let r21 = interval(-0.355 / a[(1, 0)], -0.365 / a[(1, 0)]);
    let rho_lo = r12.0.max(r21.0);
    let rho_hi = r12.1.min(r21.1);
    assert!(
        rho_lo < rho_hi,
        "no state scaling reproduces Ad: {r12:?} vs {r21:?}"
    );
    // In (alpha, alpha') coordinates the published state is (alpha, rho K x2) = (alpha, rho alpha'):
    // the scaling of alpha' is rho; the publication's normalisation is alpha' / 10.
    assert!(
        rho_lo <= 0.1 && 0.1 <= rho_hi,
        "rho interval [{rho_lo}, {rho_hi}]"
    );
    let rho = 0.1;
    // Feasible gamma given rho = 0.1, from the two printed Bd entries:
    let g1 = interval(0.085 / b[(0, 0)], 0.095 / b[(0, 0)]);
    let g2 = interval(0.905 / (rho * b[(1, 0)]), 0.915 / (rho * b[(1, 0)]));
    let (g_lo, g_hi) = (g1.0.max(g2.0), g1.1.min(g2.1));
    assert!(
        g_lo < g_hi,
        "no input scaling reproduces Bd: {g1:?} vs {g2:?}"
    );
    let gamma = 0.5 * (g_lo + g_hi);
    // In physical coordinates (alpha, alpha'), Bd_phys = K Bd and Bd_pub = diag(1, rho) Bd_phys beta
    // with the input scaling beta = gamma / K (u = beta u~).
    let beta_lo = g_lo / kk;
    let beta_hi = g_hi / kk;
    assert!(
        beta_lo > 0.316 && beta_hi < 0.320,
        "beta in [{beta_lo}, {beta_hi}]"
    );
    eprintln!(
        "E1 scaling: alpha' scale rho in [{rho_lo:.5}, {rho_hi:.5}] (0.1 used), input scale in [{beta_lo:.5}, {beta_hi:.5}] (mid {:.5}); 1/pi = {:.5}",
        gamma / kk,
        1.0 / std::f64::consts::PI
    );
    let s = [kk, rho * kk];
    let pub_a = [[0.96, 0.18], [-0.36, 0.80]];
    let pub_b = [0.09, 0.91];
    for i in 0..2 {
        for j in 0..2 {
            let scaled = s[i] * a[(i, j)] / s[j];
            assert_eq!(round2(scaled), pub_a[i][j], "Ad[{i}][{j}] = {scaled}");
        }
        let scaled_b = s[i] * b[(i, 0)] * gamma / kk;
        assert_eq!(round2(scaled_b), pub_b[i], "Bd[{i}] = {scaled_b}");
    }
    // With unit input scaling, Bd cannot be reproduced: the input scaling is real.
    assert!(round2(s[1] * b[(1, 0)] / kk) != 0.91);
}
