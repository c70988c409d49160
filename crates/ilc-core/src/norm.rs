//! Signal norms with the max over components inside (ilc-math.md §4).
//!
//! For a sampled signal f(t_i) in R^m, i = 0..N-1, t_i = i dt, with
//! a_i = max_j |f_j(t_i)|:
//!
//! - `Lp(p)`, 1 <= p < inf: (sum_i a_i^p dt)^(1/p) (left Riemann sum over all N samples);
//!   `Lp(inf)` is the sup norm.
//! - `Sup`: max_i a_i.
//! - `Lambda(l)`, l > 0: max_i exp(-l t_i) a_i.
//!
//! Lifted signals are sample-major slices of length N m.

use crate::error::CoreError;

/// A signal norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Norm {
    /// Lebesgue-p norm, p in [1, inf] (p = inf is the sup norm).
    Lp(f64),
    /// Sup norm.
    Sup,
    /// Lambda norm with weight exp(-lambda t), lambda > 0.
    Lambda(f64),
}

fn fmt_param(x: f64) -> String {
    format!("{x}")
        .replace('.', "_")
        .replace('-', "m")
        .replace('+', "")
}

impl Norm {
    /// Checks p in [1, inf] and lambda > 0 finite.
    pub fn validate(&self) -> Result<(), CoreError> {
        match *self {
            Norm::Lp(p) if p.is_nan() || p < 1.0 => Err(CoreError::InvalidNorm {
                what: "p",
                value: p,
                why: "p must lie in [1, inf]",
            }),
            Norm::Lambda(l) if !(l.is_finite() && l > 0.0) => Err(CoreError::InvalidNorm {
                what: "lambda",
                value: l,
                why: "lambda must be finite and > 0",
            }),
            _ => Ok(()),
        }
    }

    /// True for the norms the convergence theorem speaks about (Lp and sup, not lambda).
    pub fn is_lebesgue(&self) -> bool {
        !matches!(self, Norm::Lambda(_))
    }

    /// Stable column name: `err_l1`, `err_l2`, `err_linf` (Sup and Lp(inf)), `err_l<p>` for
    /// other integer p, `err_lp_3_5` for p = 3.5, `err_lambda_<λ>` with `.` replaced by `_`
    /// (e.g. `err_lambda_0_5`).
    pub fn column_name(&self) -> String {
        match *self {
            Norm::Sup => "err_linf".to_string(),
            Norm::Lp(p) if p.is_infinite() => "err_linf".to_string(),
            Norm::Lp(p) if p.fract() == 0.0 && p < 1e15 => format!("err_l{}", p as u64),
            Norm::Lp(p) => format!("err_lp_{}", fmt_param(p)),
            Norm::Lambda(l) => format!("err_lambda_{}", fmt_param(l)),
        }
    }

    /// The norm of a sample-major signal of `m` channels sampled with step `dt`.
    ///
    /// Non-finite samples give a non-finite result (NaN propagates as NaN, inf as inf).
    pub fn eval(&self, f: &[f64], m: usize, dt: f64) -> f64 {
        match *self {
            Norm::Sup => sup_norm(f, m),
            Norm::Lp(p) if p.is_infinite() => sup_norm(f, m),
            Norm::Lp(p) => lp_norm(f, m, dt, p),
            Norm::Lambda(l) => lambda_norm(f, m, dt, l),
        }
    }
}

/// max_j |f_j(t_i)| at sample i; NaN when any component is NaN.
#[inline]
fn sample_max(row: &[f64]) -> f64 {
    let mut a = 0.0_f64;
    for &v in row {
        let x = v.abs();
        if x > a || x.is_nan() {
            a = x;
            if a.is_nan() {
                return a;
            }
        }
    }
    a
}

/// Sup norm max_i max_j |f_j(t_i)|.
pub fn sup_norm(f: &[f64], m: usize) -> f64 {
    let mut a = 0.0_f64;
    for row in f.chunks_exact(m) {
        let x = sample_max(row);
        if x > a || x.is_nan() {
            a = x;
            if a.is_nan() {
                return a;
            }
        }
    }
    a
}

/// Lp norm (sum_i a_i^p dt)^(1/p), evaluated as M (sum (a_i/M)^p dt)^(1/p) with
/// M = max a_i so that large p neither overflows nor underflows.
pub fn lp_norm(f: &[f64], m: usize, dt: f64, p: f64) -> f64 {
    let big = sup_norm(f, m);
    if !big.is_finite() || big == 0.0 {
        return big;
    }
    let mut s = 0.0;
    if p == 1.0 {
        for row in f.chunks_exact(m) {
            s += sample_max(row);
        }
        return s * dt;
    }
    if p == 2.0 {
        for row in f.chunks_exact(m) {
            let x = sample_max(row) / big;
            s += x * x;
        }
    } else {
        for row in f.chunks_exact(m) {
            s += (sample_max(row) / big).powf(p);
        }
    }
    big * (s * dt).powf(1.0 / p)
}

/// Lambda norm max_i exp(-lambda t_i) max_j |f_j(t_i)|, t_i = i dt.
pub fn lambda_norm(f: &[f64], m: usize, dt: f64, lambda: f64) -> f64 {
    let mut a = 0.0_f64;
    for (i, row) in f.chunks_exact(m).enumerate() {
        let x = (-lambda * dt * i as f64).exp() * sample_max(row);
        if x > a || x.is_nan() {
            a = x;
            if a.is_nan() {
                return a;
            }
        }
    }
    a
}
