//! Matrix exponential by scaling and squaring with Padé approximants
//! (Higham, "The scaling and squaring method for the matrix exponential revisited",
//! SIAM J. Matrix Anal. Appl. 26(4), 2005, Algorithm 2.3), and zero-order hold.

use crate::dense::{all_finite, mul, one_norm, solve};
use crate::error::CoreError;
use faer::{Mat, MatRef};

/// θ_m of Higham 2005, Table 2.3 (1-norm bounds for which the [m/m] Padé approximant
/// of `exp` has backward error below the unit roundoff 2^-53).
const THETA: [(usize, f64); 4] = [
    (3, 1.495_585_217_958_292e-2),
    (5, 2.539_398_330_063_23e-1),
    (7, 9.504_178_996_162_932e-1),
    (9, 2.097_847_961_257_068),
];
const THETA_13: f64 = 5.371_920_351_148_152;

/// Coefficients b_0..b_m of the [m/m] Padé approximant of exp.
fn pade_coefficients(m: usize) -> &'static [f64] {
    match m {
        3 => &[120.0, 60.0, 12.0, 1.0],
        5 => &[30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0],
        7 => &[
            17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0,
        ],
        9 => &[
            17643225600.0,
            8821612800.0,
            2075673600.0,
            302702400.0,
            30270240.0,
            2162160.0,
            110880.0,
            3960.0,
            90.0,
            1.0,
        ],
        _ => &[
            64764752532480000.0,
            32382376266240000.0,
            7771770303897600.0,
            1187353796428800.0,
            129060195264000.0,
            10559470521600.0,
            670442572800.0,
            33522128640.0,
            1323241920.0,
            40840800.0,
            960960.0,
            16380.0,
            182.0,
            1.0,
        ],
    }
}

/// `sum_k c_k M_k` over equally sized matrices, plus `c_id * I`.
fn lin_comb(n: usize, c_id: f64, terms: &[(f64, &Mat<f64>)]) -> Mat<f64> {
    Mat::from_fn(n, n, |i, j| {
        let mut s = if i == j { c_id } else { 0.0 };
        for (c, m) in terms {
            s += c * m[(i, j)];
        }
        s
    })
}

/// Solves (V - U) R = (V + U), the Padé approximant r_m(A) = q_m(A)^-1 p_m(A).
fn pade_quotient(u: &Mat<f64>, v: &Mat<f64>) -> Mat<f64> {
    let n = u.nrows();
    let p = Mat::from_fn(n, n, |i, j| v[(i, j)] + u[(i, j)]);
    let q = Mat::from_fn(n, n, |i, j| v[(i, j)] - u[(i, j)]);
    solve(q.as_ref(), p.as_ref())
}

/// The matrix exponential `e^A` of a square matrix.
///
/// Scaling and squaring with Padé degree 3, 5, 7, 9 or 13 chosen from the 1-norm as in
/// Higham 2005. Errors when `A` is not square or has non-finite entries, or when the
/// result overflows.
pub fn expm(a: MatRef<'_, f64>) -> Result<Mat<f64>, CoreError> {
    if a.nrows() != a.ncols() {
        return Err(CoreError::NotSquare {
            matrix: "expm argument",
            rows: a.nrows(),
            cols: a.ncols(),
        });
    }
    crate::plant::check_finite("expm argument", a)?;
    let n = a.nrows();
    if n == 0 {
        return Ok(Mat::zeros(0, 0));
    }
    let norm = one_norm(a);
    let a = a.to_owned();
    let a2 = mul(a.as_ref(), a.as_ref());
    for &(m, theta) in &THETA {
        if norm <= theta {
            let b = pade_coefficients(m);
            // Powers A^2, A^4, ..., A^(m-1).
            let mut powers: Vec<Mat<f64>> = vec![a2.clone()];
            while powers.len() < (m - 1) / 2 {
                let next = mul(powers.last().expect("non-empty").as_ref(), a2.as_ref());
                powers.push(next);
            }
            let odd: Vec<(f64, &Mat<f64>)> = powers
                .iter()
                .enumerate()
                .map(|(k, p)| (b[2 * k + 3], p))
                .collect();
            let even: Vec<(f64, &Mat<f64>)> = powers
                .iter()
                .enumerate()
                .map(|(k, p)| (b[2 * k + 2], p))
                .collect();
            let u_inner = lin_comb(n, b[1], &odd);
            let u = mul(a.as_ref(), u_inner.as_ref());
            let v = lin_comb(n, b[0], &even);
            return finish(pade_quotient(&u, &v));
        }
    }
    // Degree 13 with scaling s = max(0, ceil(log2(||A||_1 / θ13))).
    let s = if norm > THETA_13 {
        (norm / THETA_13).log2().ceil().max(0.0) as i32
    } else {
        0
    };
    let scale = 2f64.powi(-s);
    let a1 = Mat::from_fn(n, n, |i, j| a[(i, j)] * scale);
    let s2 = scale * scale;
    let a2 = Mat::from_fn(n, n, |i, j| a2[(i, j)] * s2);
    let a4 = mul(a2.as_ref(), a2.as_ref());
    let a6 = mul(a4.as_ref(), a2.as_ref());
    let b = pade_coefficients(13);
    let u_hi = lin_comb(n, 0.0, &[(b[13], &a6), (b[11], &a4), (b[9], &a2)]);
    let u_hi = mul(a6.as_ref(), u_hi.as_ref());
    let u_inner = lin_comb(
        n,
        b[1],
        &[(1.0, &u_hi), (b[7], &a6), (b[5], &a4), (b[3], &a2)],
    );
    let u = mul(a1.as_ref(), u_inner.as_ref());
    let v_hi = lin_comb(n, 0.0, &[(b[12], &a6), (b[10], &a4), (b[8], &a2)]);
    let v_hi = mul(a6.as_ref(), v_hi.as_ref());
    let v = lin_comb(
        n,
        b[0],
        &[(1.0, &v_hi), (b[6], &a6), (b[4], &a4), (b[2], &a2)],
    );
    let mut r = pade_quotient(&u, &v);
    for _ in 0..s {
        r = mul(r.as_ref(), r.as_ref());
    }
    finish(r)
}

fn finish(r: Mat<f64>) -> Result<Mat<f64>, CoreError> {
    if all_finite(r.as_ref()) {
        Ok(r)
    } else {
        Err(CoreError::Numerical {
            routine: "expm",
            why: "the matrix exponential overflowed (non-finite result)",
        })
    }
}

/// Zero-order hold: `expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]`; returns (Ad, Bd).
pub fn zoh(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    dt: f64,
) -> Result<(Mat<f64>, Mat<f64>), CoreError> {
    let n = a.nrows();
    let r = b.ncols();
    let big = Mat::from_fn(n + r, n + r, |i, j| {
        if i < n && j < n {
            a[(i, j)] * dt
        } else if i < n {
            b[(i, j - n)] * dt
        } else {
            0.0
        }
    });
    let e = expm(big.as_ref())?;
    let ad = e.as_ref().submatrix(0, 0, n, n).to_owned();
    let bd = e.as_ref().submatrix(0, n, n, r).to_owned();
    Ok((ad, bd))
}
