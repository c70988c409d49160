//! Plants: continuous and discrete state space (MIMO), SISO transfer functions,
//! and the sampling grid.
//!
//! Shapes: `A` is n x n, `B` n x r, `C` m x n, `D` m x r (n may be 0 for a
//! static gain). Every constructor validates shapes and finiteness and returns a
//! [`CoreError`] naming the matrix at fault.

use crate::error::CoreError;
use crate::expm::zoh;
use faer::{Mat, MatRef};

/// Builds a matrix from row-major data (`rows[i][j]` is entry (i, j)).
///
/// `name` is used in the error when the rows have different lengths or an entry
/// is not finite. An empty slice gives a 0 x 0 matrix.
pub fn mat_from_rows<R: AsRef<[f64]>>(
    name: &'static str,
    rows: &[R],
) -> Result<Mat<f64>, CoreError> {
    let nrows = rows.len();
    let ncols = rows.first().map_or(0, |r| r.as_ref().len());
    for (i, r) in rows.iter().enumerate() {
        let r = r.as_ref();
        if r.len() != ncols {
            return Err(CoreError::RaggedRows {
                matrix: name,
                row: i,
                len: r.len(),
                expected: ncols,
            });
        }
        for (j, &v) in r.iter().enumerate() {
            if !v.is_finite() {
                return Err(CoreError::NonFinite {
                    matrix: name,
                    row: i,
                    col: j,
                    value: v,
                });
            }
        }
    }
    Ok(Mat::from_fn(nrows, ncols, |i, j| rows[i].as_ref()[j]))
}

/// Whether every entry of `v` is finite: 0 x is a zero for a finite x and NaN for an infinite or
/// NaN one, so the sums (four of them, which the compiler vectorises) are zero exactly when all
/// are finite. No sum can overflow: every term is a zero or NaN.
fn all_finite(v: &[f64]) -> bool {
    let mut acc = [0.0_f64; 4];
    let chunks = v.chunks_exact(4);
    let mut tail = 0.0;
    for x in chunks.remainder() {
        tail += x * 0.0;
    }
    for c in chunks {
        for k in 0..4 {
            acc[k] += c[k] * 0.0;
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail == 0.0
}

/// Returns an error naming the first non-finite entry of `m` (column by column).
pub(crate) fn check_finite(name: &'static str, m: MatRef<'_, f64>) -> Result<(), CoreError> {
    for j in 0..m.ncols() {
        // A contiguous column (the usual case: every job checks its reference) is checked
        // without a branch per entry; the loop below then only runs to name the entry.
        if let Some(col) = m.col(j).try_as_col_major() {
            if all_finite(col.as_slice()) {
                continue;
            }
        }
        for i in 0..m.nrows() {
            let v = m[(i, j)];
            if !v.is_finite() {
                return Err(CoreError::NonFinite {
                    matrix: name,
                    row: i,
                    col: j,
                    value: v,
                });
            }
        }
    }
    Ok(())
}

/// Validates the shapes of (A, B, C, D) and returns (n, r, m).
fn validate_abcd(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    d: MatRef<'_, f64>,
) -> Result<(usize, usize, usize), CoreError> {
    if a.nrows() != a.ncols() {
        return Err(CoreError::NotSquare {
            matrix: "A",
            rows: a.nrows(),
            cols: a.ncols(),
        });
    }
    let n = a.nrows();
    let r = b.ncols();
    let m = c.nrows();
    if b.nrows() != n {
        return Err(CoreError::ShapeMismatch {
            matrix: "B",
            rows: b.nrows(),
            cols: b.ncols(),
            expected_rows: n,
            expected_cols: r,
            why: "rows of B must equal the order n of A",
        });
    }
    if c.ncols() != n {
        return Err(CoreError::ShapeMismatch {
            matrix: "C",
            rows: c.nrows(),
            cols: c.ncols(),
            expected_rows: m,
            expected_cols: n,
            why: "columns of C must equal the order n of A",
        });
    }
    if d.nrows() != m || d.ncols() != r {
        return Err(CoreError::ShapeMismatch {
            matrix: "D",
            rows: d.nrows(),
            cols: d.ncols(),
            expected_rows: m,
            expected_cols: r,
            why: "D must be (rows of C) x (columns of B)",
        });
    }
    if m == 0 || r == 0 {
        return Err(CoreError::ShapeMismatch {
            matrix: "D",
            rows: m,
            cols: r,
            expected_rows: m.max(1),
            expected_cols: r.max(1),
            why: "a plant needs at least one output (rows of C, D) and one input (columns of B, D)",
        });
    }
    check_finite("A", a)?;
    check_finite("B", b)?;
    check_finite("C", c)?;
    check_finite("D", d)?;
    Ok((n, r, m))
}

/// A continuous-time plant `x' = A x + B u, y = C x + D u` (the publication's eq. 1).
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousPlant {
    a: Mat<f64>,
    b: Mat<f64>,
    c: Mat<f64>,
    d: Mat<f64>,
}

impl ContinuousPlant {
    /// Validated constructor from faer matrices.
    pub fn new(a: Mat<f64>, b: Mat<f64>, c: Mat<f64>, d: Mat<f64>) -> Result<Self, CoreError> {
        validate_abcd(a.as_ref(), b.as_ref(), c.as_ref(), d.as_ref())?;
        Ok(Self { a, b, c, d })
    }

    /// Validated constructor from row-major data (`a[i][j]` is entry (i, j)).
    pub fn from_rows<R: AsRef<[f64]>>(
        a: &[R],
        b: &[R],
        c: &[R],
        d: &[R],
    ) -> Result<Self, CoreError> {
        Self::new(
            mat_from_rows("A", a)?,
            mat_from_rows("B", b)?,
            mat_from_rows("C", c)?,
            mat_from_rows("D", d)?,
        )
    }

    /// The phase-variable realisation of a SISO transfer function (see [`TransferFunction::realise`]).
    pub fn from_transfer_function(tf: &TransferFunction) -> Self {
        let (a, b, c, d) = tf.realise();
        Self { a, b, c, d }
    }

    /// Zero-order-hold discretisation with step `dt` through the matrix exponential
    /// `expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]`. The result remembers this plant
    /// as its continuous source (used for the continuous kernel integrals).
    pub fn zoh(&self, dt: f64) -> Result<DiscretePlant, CoreError> {
        check_dt(dt)?;
        let (ad, bd) = zoh(self.a.as_ref(), self.b.as_ref(), dt)?;
        Ok(DiscretePlant {
            a: ad,
            b: bd,
            c: self.c.clone(),
            d: self.d.clone(),
            dt,
            source: Some(Box::new(self.clone())),
        })
    }

    /// State matrix A (n x n).
    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    /// Input matrix B (n x r).
    pub fn b(&self) -> MatRef<'_, f64> {
        self.b.as_ref()
    }
    /// Output matrix C (m x n).
    pub fn c(&self) -> MatRef<'_, f64> {
        self.c.as_ref()
    }
    /// Feed-through D (m x r).
    pub fn d(&self) -> MatRef<'_, f64> {
        self.d.as_ref()
    }
    /// State dimension n.
    pub fn n_states(&self) -> usize {
        self.a.nrows()
    }
    /// Input dimension r.
    pub fn n_inputs(&self) -> usize {
        self.b.ncols()
    }
    /// Output dimension m.
    pub fn n_outputs(&self) -> usize {
        self.c.nrows()
    }
}

/// A discrete-time plant `x(i+1) = Ad x(i) + Bd u(i), y(i) = C x(i) + D u(i)` with step `dt`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscretePlant {
    a: Mat<f64>,
    b: Mat<f64>,
    c: Mat<f64>,
    d: Mat<f64>,
    dt: f64,
    source: Option<Box<ContinuousPlant>>,
}

fn check_dt(dt: f64) -> Result<(), CoreError> {
    if dt.is_finite() && dt > 0.0 {
        Ok(())
    } else {
        Err(CoreError::InvalidDt { dt })
    }
}

impl DiscretePlant {
    /// Validated constructor from faer matrices (`dt` > 0 is the sampling step the norms weight by).
    pub fn new(
        a: Mat<f64>,
        b: Mat<f64>,
        c: Mat<f64>,
        d: Mat<f64>,
        dt: f64,
    ) -> Result<Self, CoreError> {
        validate_abcd(a.as_ref(), b.as_ref(), c.as_ref(), d.as_ref())?;
        check_dt(dt)?;
        Ok(Self {
            a,
            b,
            c,
            d,
            dt,
            source: None,
        })
    }

    /// Validated constructor from row-major data.
    pub fn from_rows<R: AsRef<[f64]>>(
        a: &[R],
        b: &[R],
        c: &[R],
        d: &[R],
        dt: f64,
    ) -> Result<Self, CoreError> {
        Self::new(
            mat_from_rows("A", a)?,
            mat_from_rows("B", b)?,
            mat_from_rows("C", c)?,
            mat_from_rows("D", d)?,
            dt,
        )
    }

    /// A discrete transfer function num(z)/den(z) realised in phase-variable form.
    pub fn from_transfer_function(tf: &TransferFunction, dt: f64) -> Result<Self, CoreError> {
        check_dt(dt)?;
        let (a, b, c, d) = tf.realise();
        Ok(Self {
            a,
            b,
            c,
            d,
            dt,
            source: None,
        })
    }

    /// State matrix Ad (n x n).
    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    /// Input matrix Bd (n x r).
    pub fn b(&self) -> MatRef<'_, f64> {
        self.b.as_ref()
    }
    /// Output matrix C (m x n).
    pub fn c(&self) -> MatRef<'_, f64> {
        self.c.as_ref()
    }
    /// Feed-through D (m x r).
    pub fn d(&self) -> MatRef<'_, f64> {
        self.d.as_ref()
    }
    /// Sampling step.
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// The continuous plant this one was discretised from by [`ContinuousPlant::zoh`], if any.
    pub fn continuous_source(&self) -> Option<&ContinuousPlant> {
        self.source.as_deref()
    }
    /// State dimension n.
    pub fn n_states(&self) -> usize {
        self.a.nrows()
    }
    /// Input dimension r.
    pub fn n_inputs(&self) -> usize {
        self.b.ncols()
    }
    /// Output dimension m.
    pub fn n_outputs(&self) -> usize {
        self.c.nrows()
    }
    /// [`structural_states`] of this plant: the states its recursions from x = 0 run on.
    pub fn structural_states(&self) -> Vec<usize> {
        let (a, b, c) = (self.a.as_ref(), self.b.as_ref(), self.c.as_ref());
        structural_states(
            self.n_states(),
            self.n_inputs(),
            self.n_outputs(),
            |i, j| a[(i, j)],
            |i, j| b[(i, j)],
            |i, j| c[(i, j)],
        )
    }
}

/// A SISO rational transfer function num/den, coefficients in *descending* powers
/// (`[1.0, 2.0, 5.0]` is `s^2 + 2 s + 5`). Stored stripped of leading zeros, with a
/// monic denominator.
#[derive(Debug, Clone, PartialEq)]
pub struct TransferFunction {
    num: Vec<f64>,
    den: Vec<f64>,
}

fn strip_poly(which: &'static str, p: &[f64]) -> Result<Vec<f64>, CoreError> {
    for (index, &value) in p.iter().enumerate() {
        if !value.is_finite() {
            return Err(CoreError::NonFiniteCoefficient {
                which,
                index,
                value,
            });
        }
    }
    match p.iter().position(|&v| v != 0.0) {
        Some(first) => Ok(p[first..].to_vec()),
        None => Err(CoreError::ZeroPolynomial { which }),
    }
}

impl TransferFunction {
    /// Validates num/den (finite, not all zero, proper: deg num <= deg den) and normalises
    /// the denominator to be monic.
    pub fn new(num: &[f64], den: &[f64]) -> Result<Self, CoreError> {
        let den = strip_poly("denominator", den)?;
        let num = match strip_poly("numerator", num) {
            Ok(n) => n,
            // A zero numerator is a valid (if useless) transfer function; keep it as [0].
            Err(CoreError::ZeroPolynomial { .. }) if !num.is_empty() => vec![0.0],
            Err(e) => return Err(e),
        };
        if num.len() > den.len() {
            return Err(CoreError::ImproperTransferFunction {
                num_degree: num.len() - 1,
                den_degree: den.len() - 1,
            });
        }
        let lead = den[0];
        Ok(Self {
            num: num.iter().map(|v| v / lead).collect(),
            den: den.iter().map(|v| v / lead).collect(),
        })
    }

    /// Numerator coefficients (descending powers, scaled by the denominator's leading coefficient).
    pub fn numerator(&self) -> &[f64] {
        &self.num
    }
    /// Monic denominator coefficients (descending powers).
    pub fn denominator(&self) -> &[f64] {
        &self.den
    }

    /// Phase-variable (controllable canonical) realisation, states ordered by ascending
    /// derivative: with den = s^n + a1 s^(n-1) + ... + an and num = b0 s^n + ... + bn,
    /// `A` has ones on the superdiagonal and last row `[-an, ..., -a1]`, `B = e_n`,
    /// `C = [bn - b0 an, ..., b1 - b0 a1]`, `D = b0`. For `k / (s^2 + ...)` the states
    /// are (y/k, y'/k): a diagonal scaling of (y, y').
    pub fn realise(&self) -> (Mat<f64>, Mat<f64>, Mat<f64>, Mat<f64>) {
        let n = self.den.len() - 1;
        let mut num = vec![0.0; n + 1 - self.num.len()];
        num.extend_from_slice(&self.num);
        let b0 = num[0];
        let a = Mat::from_fn(n, n, |i, j| {
            if i + 1 < n {
                if j == i + 1 {
                    1.0
                } else {
                    0.0
                }
            } else {
                // last row: -a_{n-j}
                -self.den[n - j]
            }
        });
        let b = Mat::from_fn(n, 1, |i, _| if i + 1 == n { 1.0 } else { 0.0 });
        let c = Mat::from_fn(1, n, |_, j| num[n - j] - b0 * self.den[n - j]);
        let d = Mat::from_fn(1, 1, |_, _| b0);
        (a, b, c, d)
    }
}

/// The states the zero-state response from input to output depends on, from the sparsity of
/// A (n x n), B (n x r) and C (m x n) alone: those an input reaches through nonzero entries of B
/// and A that also reach an output through nonzero entries of A and C, in increasing order.
///
/// Every other state either stays exactly zero in a recursion from x = 0 (no input reaches it)
/// or never feeds an output, so a recursion over the kept states alone does the same operations
/// on them in the same order: every finite result is the same to the bit (a dropped term was
/// +-0 times a coefficient, or a coefficient 0 times a state). E3's second state (uncontrollable:
/// its row of B is 0 and nothing drives it) is such a state. `a`, `b`, `c` give matrix entries;
/// a NaN entry counts as nonzero.
pub fn structural_states(
    n: usize,
    r: usize,
    m: usize,
    a: impl Fn(usize, usize) -> f64,
    b: impl Fn(usize, usize) -> f64,
    c: impl Fn(usize, usize) -> f64,
) -> Vec<usize> {
    // Graph search over the state graph: edge i -> j where a(j, i) != 0 (state i drives j).
    let close = |seed: Vec<bool>, edge: &dyn Fn(usize, usize) -> bool| {
        let mut seen = seed;
        let mut todo: Vec<usize> = (0..n).filter(|&i| seen[i]).collect();
        while let Some(i) = todo.pop() {
            for (j, s) in seen.iter_mut().enumerate() {
                if !*s && edge(i, j) {
                    *s = true;
                    todo.push(j);
                }
            }
        }
        seen
    };
    let reached = close(
        (0..n).map(|j| (0..r).any(|k| b(j, k) != 0.0)).collect(),
        &|i, j| a(j, i) != 0.0,
    );
    let observed = close(
        (0..n).map(|j| (0..m).any(|l| c(l, j) != 0.0)).collect(),
        &|i, j| a(i, j) != 0.0,
    );
    (0..n).filter(|&j| reached[j] && observed[j]).collect()
}

/// Number of samples N = round(T/dt) + 1 on the horizon [0, T] (both ends included).
///
/// Errors when dt is not positive, T is negative or non-finite, or T is not a whole
/// number of steps (relative tolerance 1e-9 on T/dt).
pub fn samples_for_horizon(horizon: f64, dt: f64) -> Result<usize, CoreError> {
    check_dt(dt)?;
    if !horizon.is_finite() || horizon < 0.0 {
        return Err(CoreError::InvalidHorizon { horizon });
    }
    let ratio = horizon / dt;
    let steps = ratio.round();
    if (ratio - steps).abs() > 1e-9 * ratio.max(1.0) || steps > (usize::MAX / 4) as f64 {
        return Err(CoreError::HorizonNotMultiple { horizon, dt, ratio });
    }
    Ok(steps as usize + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The first non-finite entry column by column, by the plain definition.
    fn first_non_finite(m: MatRef<'_, f64>) -> Option<(usize, usize, f64)> {
        (0..m.ncols())
            .flat_map(|j| (0..m.nrows()).map(move |i| (i, j)))
            .map(|(i, j)| (i, j, m[(i, j)]))
            .find(|(_, _, v)| !v.is_finite())
    }

    fn entry() -> impl Strategy<Value = f64> {
        prop_oneof![
            8 => -1e300..1e300_f64,
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
            1 => Just(f64::NAN),
            1 => Just(-0.0),
            1 => Just(f64::MAX),
        ]
    }

    proptest! {
        /// `check_finite` names the first non-finite entry (or none), in contiguous columns
        /// (the vectorised check) and in a transposed view (strided columns, the plain loop).
        #[test]
        fn check_finite_names_the_first_non_finite_entry(
            rows in 0usize..11,
            cols in 0usize..4,
            values in prop::collection::vec(entry(), 44),
        ) {
            let m = Mat::from_fn(rows, cols, |i, j| values[i * 4 + j]);
            for view in [m.as_ref(), m.as_ref().transpose()] {
                let got = check_finite("M", view);
                match first_non_finite(view) {
                    None => prop_assert!(got.is_ok(), "{got:?}"),
                    Some((i, j, v)) => match got {
                        Err(CoreError::NonFinite { matrix, row, col, value }) => {
                            prop_assert_eq!(matrix, "M");
                            prop_assert_eq!((row, col), (i, j));
                            prop_assert_eq!(value.to_bits(), v.to_bits());
                        }
                        other => prop_assert!(false, "expected entry ({i}, {j}): {other:?}"),
                    },
                }
            }
        }
    }
}
