//! Small dense-matrix helpers used across the crate (sequential, allocation-explicit).

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Accum, Mat, MatRef, Par};

/// `a * b` as a new matrix (sequential).
pub(crate) fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(a.nrows(), b.ncols());
    matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// Induced infinity norm (max absolute row sum). Zero for an empty matrix.
pub(crate) fn inf_norm(a: MatRef<'_, f64>) -> f64 {
    let mut best = 0.0_f64;
    for i in 0..a.nrows() {
        let mut s = 0.0;
        for j in 0..a.ncols() {
            s += a[(i, j)].abs();
        }
        if s > best || s.is_nan() {
            best = s;
        }
    }
    best
}

/// Induced 1-norm (max absolute column sum).
pub(crate) fn one_norm(a: MatRef<'_, f64>) -> f64 {
    inf_norm(a.transpose())
}

/// `I - a` for square `a`.
pub(crate) fn identity_minus(a: MatRef<'_, f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| {
        (if i == j { 1.0 } else { 0.0 }) - a[(i, j)]
    })
}

/// `I + a` for square `a`.
pub(crate) fn identity_plus(a: MatRef<'_, f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| {
        (if i == j { 1.0 } else { 0.0 }) + a[(i, j)]
    })
}

/// Solves `a x = b` by LU with partial pivoting.
pub(crate) fn solve(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    a.partial_piv_lu().solve(b)
}

/// Inverse of a square matrix (full pivoting) and its infinity norm, which is infinite
/// when the inverse is not finite (singular matrix).
pub(crate) fn inverse_with_norm(a: MatRef<'_, f64>) -> (Mat<f64>, f64) {
    if a.nrows() == 0 {
        return (Mat::zeros(0, 0), 0.0);
    }
    let inv = a.full_piv_lu().inverse();
    let ni = inf_norm(inv.as_ref());
    let ni = if ni.is_finite() && all_finite(inv.as_ref()) {
        ni
    } else {
        f64::INFINITY
    };
    (inv, ni)
}

/// True when every entry is finite.
pub(crate) fn all_finite(a: MatRef<'_, f64>) -> bool {
    (0..a.ncols()).all(|j| (0..a.nrows()).all(|i| a[(i, j)].is_finite()))
}

/// Largest absolute entry (0 for empty).
pub(crate) fn max_abs(a: MatRef<'_, f64>) -> f64 {
    let mut best = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            best = best.max(a[(i, j)].abs());
        }
    }
    best
}

/// Largest absolute entrywise difference of two equally shaped matrices.
pub(crate) fn max_abs_diff(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let mut best = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            let d = (a[(i, j)] - b[(i, j)]).abs();
            if d > best || d.is_nan() {
                best = d;
            }
        }
    }
    best
}
