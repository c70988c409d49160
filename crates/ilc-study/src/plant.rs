//! Resolved plants: state-space matrices (or, for a plant known by its impulse response, its
//! Markov parameters) as plain row-major data, plus the axes of a parameterised family. No numerics beyond realising a transfer function or the built-in
//! second-order model; discretisation and everything after it belong to ilc-core.

use std::sync::Arc;

use crate::grid::Grid;

/// A dense matrix stored row-major: element (i, j) is `data[i * cols + j]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Matrix {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// `rows * cols` values, row by row.
    pub data: Vec<f64>,
}

impl Matrix {
    /// A `rows x cols` matrix of zeros.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            data: vec![0.0; rows * cols],
        }
    }

    /// Element (i, j).
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.data[i * self.cols + j]
    }

    /// Sets element (i, j).
    pub fn set(&mut self, i: usize, j: usize, v: f64) {
        self.data[i * self.cols + j] = v;
    }

    /// This matrix with every element multiplied by `factor`.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            rows: self.rows,
            cols: self.cols,
            data: self
                .data
                .iter()
                .map(|v| crate::grid::normalise_zero(v * factor))
                .collect(),
        }
    }
}

/// The four matrices of x' = A x + B u, y = C x + D u (or x(i+1) = Ad x(i) + Bd u(i)).
#[derive(Clone, Debug, PartialEq)]
pub struct StateSpace {
    /// State matrix (n x n): A, or Ad for a discrete plant.
    pub a: Matrix,
    /// Input matrix (n x r): B, or Bd.
    pub b: Matrix,
    /// Output matrix (m x n).
    pub c: Matrix,
    /// Feed-through (m x r).
    pub d: Matrix,
}

impl StateSpace {
    /// Number of states n.
    pub fn states(&self) -> usize {
        self.a.rows
    }
    /// Number of inputs r.
    pub fn inputs(&self) -> usize {
        self.b.cols
    }
    /// Number of outputs m.
    pub fn outputs(&self) -> usize {
        self.c.rows
    }
}

/// A plant known only by its Markov parameters h_0 = D, h_1, h_2, ... (a measured impulse
/// response, sampled at `dt`): no state, no free response, no state-space kernel.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkovModel {
    /// Stacked blocks, shared by every job of the plant: block j (m x r) is rows
    /// j m .. (j+1) m, so element (j m + a, b) is entry (a, b) of h_j.
    pub blocks: Arc<Matrix>,
    /// Outputs m (rows of each block).
    pub outputs: usize,
    /// The sampling step of the parameters in seconds (equal to the job's `sampling.dt`).
    pub dt: f64,
}

impl MarkovModel {
    /// Number of Markov parameters given (the longest trial has this many samples).
    pub fn len(&self) -> usize {
        self.blocks.rows / self.outputs.max(1)
    }
    /// Whether no parameter is given (never true for a validated study).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Inputs r (columns of each block).
    pub fn inputs(&self) -> usize {
        self.blocks.cols
    }
}

/// A plant model ready for the engine: continuous (to be discretised by ZOH with the job's
/// dt), already discrete with its own step, or given by its Markov parameters.
#[derive(Clone, Debug, PartialEq)]
pub enum PlantModel {
    /// Continuous time; the engine discretises it with the job's `sampling.dt`.
    Continuous(StateSpace),
    /// Discrete time with step `dt` (equal to the job's `sampling.dt`).
    Discrete {
        /// Ad, Bd, C, D.
        ss: StateSpace,
        /// The model's sampling step in seconds.
        dt: f64,
    },
    /// Markov parameters only, sampled at their own `dt`.
    Markov(MarkovModel),
}

impl PlantModel {
    /// The state-space matrices (continuous or discrete); `None` for Markov parameters.
    pub fn state_space(&self) -> Option<&StateSpace> {
        match self {
            PlantModel::Continuous(ss) | PlantModel::Discrete { ss, .. } => Some(ss),
            PlantModel::Markov(_) => None,
        }
    }
    /// Number of outputs m.
    pub fn outputs(&self) -> usize {
        match self {
            PlantModel::Continuous(ss) | PlantModel::Discrete { ss, .. } => ss.outputs(),
            PlantModel::Markov(mk) => mk.outputs,
        }
    }
    /// Number of inputs r.
    pub fn inputs(&self) -> usize {
        match self {
            PlantModel::Continuous(ss) | PlantModel::Discrete { ss, .. } => ss.inputs(),
            PlantModel::Markov(mk) => mk.inputs(),
        }
    }
    /// Number of states n (0 for Markov parameters).
    pub fn states(&self) -> usize {
        self.state_space().map_or(0, StateSpace::states)
    }
    /// The model's own sampling step (discrete and Markov models), which fixes the job's dt.
    pub fn own_dt(&self) -> Option<f64> {
        match self {
            PlantModel::Continuous(_) => None,
            PlantModel::Discrete { dt, .. } => Some(*dt),
            PlantModel::Markov(mk) => Some(mk.dt),
        }
    }
}

/// How a plant was written in the study file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlantKind {
    /// `kind = "continuous"`: A, B, C, D.
    Continuous,
    /// `kind = "discrete"`: Ad, Bd, C, D, dt.
    Discrete,
    /// `kind = "transfer-function"`: num, den (realised in controllable canonical form).
    TransferFunction,
    /// `kind = "second-order"`: kappa w0^2 / (s^2 + 2 delta w0 s + w0^2).
    SecondOrder,
    /// `kind = "markov"`: Markov parameters h_0, h_1, ... (inline or from a file) and dt.
    Markov,
}

impl PlantKind {
    /// The name used in study files.
    pub fn name(self) -> &'static str {
        match self {
            PlantKind::Continuous => "continuous",
            PlantKind::Discrete => "discrete",
            PlantKind::TransferFunction => "transfer-function",
            PlantKind::SecondOrder => "second-order",
            PlantKind::Markov => "markov",
        }
    }
}

/// Which matrix a `scale` multiplies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MatrixName {
    /// A (or Ad).
    A,
    /// B (or Bd).
    B,
    /// C.
    C,
    /// D.
    D,
    /// Every Markov parameter h_0, h_1, ... of a `markov` plant.
    H,
}

/// One parameter axis of a plant family.
#[derive(Clone, Debug, PartialEq)]
pub enum FamilyAxis {
    /// A parameter of the second-order model: `kappa`, `w0` or `delta`.
    SecondOrder {
        /// Parameter name.
        name: &'static str,
        /// Its values.
        grid: Grid,
    },
    /// A factor multiplying one matrix.
    Scale {
        /// The matrix.
        matrix: MatrixName,
        /// Its factors.
        grid: Grid,
    },
}

impl FamilyAxis {
    /// The axis' values.
    pub fn grid(&self) -> &Grid {
        match self {
            FamilyAxis::SecondOrder { grid, .. } | FamilyAxis::Scale { grid, .. } => grid,
        }
    }
    /// Column name for result tables: `kappa`, `w0`, `delta`, `scale_A` ...
    pub fn label(&self) -> String {
        match self {
            FamilyAxis::SecondOrder { name, .. } => (*name).to_owned(),
            FamilyAxis::Scale { matrix, .. } => format!("scale_{matrix:?}"),
        }
    }
}

/// How many samples a trial has: by horizon T (N = round(T/dt) + 1) or directly.
#[derive(Clone, Debug, PartialEq)]
pub enum Length {
    /// Horizon T in seconds.
    Horizon(Grid),
    /// Number of samples N.
    Samples(Grid),
}

/// A plant as declared: template, family axes and sampling axes.
#[derive(Clone, Debug, PartialEq)]
pub struct PlantSpec {
    /// Name (a label: not part of job keys).
    pub name: Arc<str>,
    /// How the plant was written.
    pub kind: PlantKind,
    /// The fixed model (for `second-order`, the model at the first parameter point).
    pub base: PlantModel,
    /// Parameter axes (second-order parameters, then scales), in file order.
    pub axes: Vec<FamilyAxis>,
    /// Nominal initial state x0 (length n).
    pub x0: Vec<f64>,
    /// Sampling steps (for a discrete plant: its own `dt`, one value).
    pub dt: Grid,
    /// Trial length axis.
    pub length: Length,
}

/// The sampling of one job: t_i = i * dt, i = 0..n_samples-1 (t_0 = 0, both ends of [0, T]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampling {
    /// Step in seconds.
    pub dt: f64,
    /// Number of samples N = round(T/dt) + 1.
    pub n_samples: usize,
}

impl Sampling {
    /// The horizon T = (N - 1) dt.
    pub fn horizon(&self) -> f64 {
        (self.n_samples.saturating_sub(1)) as f64 * self.dt
    }
}

/// One point of a plant family: the model the engine will run.
#[derive(Clone, Debug, PartialEq)]
pub struct PlantPoint {
    /// The plant's name (label).
    pub name: Arc<str>,
    /// Index of the plant in the study's `plants` list.
    pub plant_index: usize,
    /// Index of this family point within the plant (0 for a fixed plant).
    pub point_index: u64,
    /// How the plant was written.
    pub kind: PlantKind,
    /// Values of the family axes at this point (`kappa`, `scale_B`, ...), for result columns.
    pub params: Vec<(String, f64)>,
    /// The model.
    pub model: PlantModel,
    /// Nominal initial state.
    pub x0: Vec<f64>,
}

impl PlantSpec {
    /// Number of family points (product of the family axes).
    pub fn family_len(&self) -> Option<u64> {
        self.axes
            .iter()
            .try_fold(1u64, |acc, a| acc.checked_mul(a.grid().len()))
    }

    /// Number of sampling points (dt values x length values).
    pub fn sampling_len(&self) -> Option<u64> {
        let l = match &self.length {
            Length::Horizon(g) | Length::Samples(g) => g.len(),
        };
        self.dt.len().checked_mul(l)
    }

    /// Number of cases (family x sampling).
    pub fn case_len(&self) -> Option<u64> {
        self.family_len()?.checked_mul(self.sampling_len()?)
    }

    /// The sampling of sampling point `i` (dt varies slowest).
    pub fn sampling(&self, i: u64) -> Sampling {
        let (g, horizon) = match &self.length {
            Length::Horizon(g) => (g, true),
            Length::Samples(g) => (g, false),
        };
        let nl = g.len().max(1);
        let dt = self.dt.get(i / nl);
        let l = g.get(i % nl);
        let n_samples = if horizon {
            samples_for(l, dt).unwrap_or(0)
        } else {
            l as usize
        };
        Sampling { dt, n_samples }
    }

    /// The model at family point `i` (mixed radix over the axes, last axis fastest).
    pub fn point(&self, plant_index: usize, i: u64) -> PlantPoint {
        let mut rem = i;
        let mut values = vec![0.0; self.axes.len()];
        for (k, axis) in self.axes.iter().enumerate().rev() {
            let n = axis.grid().len().max(1);
            values[k] = axis.grid().get(rem % n);
            rem /= n;
        }
        let mut model = self.base.clone();
        let (mut kappa, mut w0, mut delta) = (None, None, None);
        for (axis, v) in self.axes.iter().zip(&values) {
            if let FamilyAxis::SecondOrder { name, .. } = axis {
                match *name {
                    "kappa" => kappa = Some(*v),
                    "w0" => w0 = Some(*v),
                    _ => delta = Some(*v),
                }
            }
        }
        if let (Some(k), Some(w), Some(d)) = (kappa, w0, delta) {
            model = PlantModel::Continuous(second_order(k, w, d));
        }
        for (axis, v) in self.axes.iter().zip(&values) {
            if let FamilyAxis::Scale { matrix, .. } = axis {
                let m = match (&mut model, matrix) {
                    (PlantModel::Markov(mk), _) => {
                        // Validation allows only H on a Markov plant.
                        mk.blocks = Arc::new(mk.blocks.scaled(*v));
                        continue;
                    }
                    (PlantModel::Continuous(ss) | PlantModel::Discrete { ss, .. }, matrix) => {
                        match matrix {
                            MatrixName::A => &mut ss.a,
                            MatrixName::B => &mut ss.b,
                            MatrixName::C => &mut ss.c,
                            MatrixName::D => &mut ss.d,
                            // Validation allows H only on a Markov plant.
                            MatrixName::H => continue,
                        }
                    }
                };
                *m = m.scaled(*v);
            }
        }
        PlantPoint {
            name: self.name.clone(),
            plant_index,
            point_index: i,
            kind: self.kind,
            params: self
                .axes
                .iter()
                .map(FamilyAxis::label)
                .zip(values)
                .collect(),
            model,
            x0: self.x0.clone(),
        }
    }
}

/// N = round(T/dt) + 1 when T is a whole number of steps (within 1e-9 steps), else `None`.
pub fn samples_for(horizon: f64, dt: f64) -> Option<usize> {
    let steps = horizon / dt;
    let r = steps.round();
    if !(r.is_finite() && r >= 0.0)
        || (steps - r).abs() > 1e-9 * r.max(1.0)
        || r >= (u32::MAX as f64)
    {
        return None;
    }
    Some(r as usize + 1)
}

/// The built-in second-order model kappa w0^2 / (s^2 + 2 delta w0 s + w0^2) in the
/// realisation with states (y, y'):
/// `A = [[0, 1], [-w0^2, -2 delta w0]], B = [[0], [kappa w0^2]], C = [[1, 0]], D = [[0]]`.
pub fn second_order(kappa: f64, w0: f64, delta: f64) -> StateSpace {
    let z = crate::grid::normalise_zero;
    StateSpace {
        a: Matrix {
            rows: 2,
            cols: 2,
            data: vec![0.0, 1.0, z(-w0 * w0), z(-2.0 * delta * w0)],
        },
        b: Matrix {
            rows: 2,
            cols: 1,
            data: vec![0.0, z(kappa * w0 * w0)],
        },
        c: Matrix {
            rows: 1,
            cols: 2,
            data: vec![1.0, 0.0],
        },
        d: Matrix::zeros(1, 1),
    }
}

/// The controllable canonical realisation of num(s)/den(s) (coefficients in descending powers),
/// ilc-core's [`ilc_core::TransferFunction::realise`]: A is the companion matrix of the monic
/// denominator, B = e_n, D = b0. Signed zeros are made +0 (the job key hashes these values).
/// Validation has already checked what [`ilc_core::TransferFunction::new`] checks (finite,
/// non-zero, proper, deg den >= 1), so its error is only a fallback.
pub fn transfer_function(num: &[f64], den: &[f64]) -> Result<StateSpace, ilc_core::CoreError> {
    let (a, b, c, d) = ilc_core::TransferFunction::new(num, den)?.realise();
    let z = crate::grid::normalise_zero;
    let matrix = |rows: usize, cols: usize, at: &dyn Fn(usize, usize) -> f64| {
        let mut m = Matrix::zeros(rows, cols);
        for i in 0..rows {
            for j in 0..cols {
                m.set(i, j, z(at(i, j)));
            }
        }
        m
    };
    Ok(StateSpace {
        a: matrix(a.nrows(), a.ncols(), &|i, j| a[(i, j)]),
        b: matrix(b.nrows(), b.ncols(), &|i, j| b[(i, j)]),
        c: matrix(c.nrows(), c.ncols(), &|i, j| c[(i, j)]),
        d: matrix(d.nrows(), d.ncols(), &|i, j| d[(i, j)]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Evaluates C (sI - A)^-1 B + D at a real s by solving with Gaussian elimination.
    #[allow(clippy::needless_range_loop)]
    fn eval_tf(ss: &StateSpace, s: f64) -> f64 {
        let n = ss.states();
        let mut m = vec![vec![0.0; n + 1]; n];
        for i in 0..n {
            for j in 0..n {
                m[i][j] = if i == j { s } else { 0.0 } - ss.a.get(i, j);
            }
            m[i][n] = ss.b.get(i, 0);
        }
        for col in 0..n {
            let p = (col..n)
                .max_by(|&x, &y| m[x][col].abs().total_cmp(&m[y][col].abs()))
                .unwrap();
            m.swap(col, p);
            for r in 0..n {
                if r != col {
                    let f = m[r][col] / m[col][col];
                    for c in col..=n {
                        m[r][c] -= f * m[col][c];
                    }
                }
            }
        }
        let x: Vec<f64> = (0..n).map(|i| m[i][n] / m[i][i]).collect();
        (0..n).map(|j| ss.c.get(0, j) * x[j]).sum::<f64>() + ss.d.get(0, 0)
    }

    fn poly(c: &[f64], s: f64) -> f64 {
        c.iter().fold(0.0, |acc, v| acc * s + v)
    }

    #[test]
    fn transfer_function_realisation_matches_the_ratio() {
        let cases: [(&[f64], &[f64]); 4] = [
            (&[1.0], &[1.0, 2.0, 1.0]),
            (&[2.0, 3.0], &[4.0, 1.0, 5.0, 2.0]),
            (&[1.0, 0.5, 2.0], &[2.0, 3.0, 1.0]),
            (&[3.0], &[1.5]),
        ];
        for (num, den) in cases {
            let ss = transfer_function(num, den).unwrap();
            for s in [0.3, 1.7, 4.0] {
                let want = poly(num, s) / poly(den, s);
                let got = eval_tf(&ss, s);
                assert!(
                    (want - got).abs() < 1e-12 * want.abs().max(1.0),
                    "{num:?}/{den:?} at {s}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn second_order_matches_its_transfer_function() {
        let (k, w, d) = (7.91, 14.14, 0.31);
        let ss = second_order(k, w, d);
        for s in [0.5, 3.0, 20.0] {
            let want = k * w * w / (s * s + 2.0 * d * w * s + w * w);
            assert!((eval_tf(&ss, s) - want).abs() < 1e-12 * want.abs());
        }
    }

    #[test]
    fn samples_for_requires_whole_steps() {
        assert_eq!(samples_for(2.0, 0.01), Some(201));
        assert_eq!(samples_for(1.0, 0.02), Some(51));
        assert_eq!(samples_for(1.0, 0.001), Some(1001));
        assert_eq!(samples_for(1.0, 0.3), None);
    }
}
