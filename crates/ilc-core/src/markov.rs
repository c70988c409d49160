//! Markov parameters, relative degree, free response and the lifted plant.
//!
//! Lifted vectors are sample-major: entry `i * m + j` is channel j at sample i.

use crate::dense::{max_abs, mul};
use crate::plant::DiscretePlant;
use faer::{Mat, MatRef};

/// Relative tolerance used by [`relative_degree`]: h_j counts as zero when its largest
/// entry is at most this times the largest entry of all h_j on the horizon.
pub const RELATIVE_DEGREE_TOL: f64 = 1e-10;

/// The Markov parameters h_0 = D, h_j = C Ad^(j-1) Bd for j = 0..n_samples-1, stacked
/// into an (n_samples m) x r matrix (block j = rows j m .. (j+1) m).
pub fn markov_parameters(plant: &DiscretePlant, n_samples: usize) -> Mat<f64> {
    let m = plant.n_outputs();
    let r = plant.n_inputs();
    let mut out = Mat::zeros(n_samples * m, r);
    if n_samples == 0 {
        return out;
    }
    out.as_mut().submatrix_mut(0, 0, m, r).copy_from(plant.d());
    // x_j = Ad^(j-1) Bd, advanced by one multiplication per sample.
    let mut x = plant.b().to_owned();
    for j in 1..n_samples {
        let h = mul(plant.c(), x.as_ref());
        out.as_mut().submatrix_mut(j * m, 0, m, r).copy_from(&h);
        x = mul(plant.a(), x.as_ref());
    }
    out
}

/// Block j of a stacked Markov matrix (m x r).
pub fn markov_block(markov: MatRef<'_, f64>, m: usize, j: usize) -> MatRef<'_, f64> {
    markov.submatrix(j * m, 0, m, markov.ncols())
}

/// Relative degree lam: the smallest j with h_j != 0 relative to [`RELATIVE_DEGREE_TOL`]
/// times the largest |h_j| on the horizon. `None` when every h_j vanishes.
pub fn relative_degree(markov: MatRef<'_, f64>, m: usize) -> Option<usize> {
    let n_samples = markov.nrows() / m.max(1);
    let scale = max_abs(markov);
    if scale == 0.0 || !scale.is_finite() {
        return None;
    }
    (0..n_samples).find(|&j| max_abs(markov_block(markov, m, j)) > RELATIVE_DEGREE_TOL * scale)
}

/// Block lower-triangular Toeplitz matrix with block (i, j) = blocks_j-th block `h_(i-j)`
/// for i >= j; `blocks` is a stacked (N p) x q matrix of N blocks of size p x q.
pub fn block_toeplitz_lower(blocks: MatRef<'_, f64>, p: usize) -> Mat<f64> {
    let q = blocks.ncols();
    let n = blocks.nrows() / p.max(1);
    let mut out = Mat::zeros(n * p, n * q);
    for j in 0..n {
        // Column block j holds blocks 0..n-j starting at row block j.
        let len = (n - j) * p;
        out.as_mut()
            .submatrix_mut(j * p, j * q, len, q)
            .copy_from(blocks.submatrix(0, 0, len, q));
    }
    out
}

/// The lifted plant G (N m x N r): y = G u + O x0 over one trial.
pub fn lifted_plant(plant: &DiscretePlant, n_samples: usize) -> Mat<f64> {
    block_toeplitz_lower(
        markov_parameters(plant, n_samples).as_ref(),
        plant.n_outputs(),
    )
}

/// The free-response (observability) matrix O = [C; C Ad; ...; C Ad^(N-1)] (N m x n).
pub fn free_response(plant: &DiscretePlant, n_samples: usize) -> Mat<f64> {
    let m = plant.n_outputs();
    let n = plant.n_states();
    let mut out = Mat::zeros(n_samples * m, n);
    let mut ca = plant.c().to_owned();
    for i in 0..n_samples {
        out.as_mut().submatrix_mut(i * m, 0, m, n).copy_from(&ca);
        ca = mul(ca.as_ref(), plant.a());
    }
    out
}
