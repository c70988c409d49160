//! The lifted operators of one (plant, N, lead, K2): built once, shared by many jobs.

use crate::bounds::Bounds;
use crate::dense::{identity_plus, inf_norm, inverse_with_norm, mul};
use crate::error::CoreError;
use crate::law::NormalisedLaw;
use crate::markov::{
    block_toeplitz_lower, free_response, markov_block, markov_parameters, relative_degree,
};
use crate::plant::{check_finite, DiscretePlant};
use faer::{Mat, MatRef};
use std::sync::OnceLock;

/// Sensitivity of the algebraic loop, ||(I + D K2)^-1|| (1 + ||D K2||), above which the
/// current-trial feedback counts as ill-posed: relative rounding of the loop's entries is
/// amplified by this factor in every sample's solve.
pub const FEEDTHROUGH_CONDITION_LIMIT: f64 = 1e12;

/// Which lead (shift of the learning terms) to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Lead {
    /// The plant's relative degree, detected from the Markov parameters.
    #[default]
    Auto,
    /// A fixed lead (may differ from the relative degree; the bounds then say what it does).
    Fixed(usize),
}

/// Precomputed lifted operators for one (plant, N, lead, K2).
///
/// Built from a state-space plant ([`Operator::new`], [`Operator::new_structured`]) or from
/// the plant's Markov parameters alone ([`Operator::from_markov`]: a measured impulse
/// response, with no state, no free response and no state-space kernel). Holds the Markov
/// parameters, the lifted plant G, the free response O, and the
/// closed-loop operators T = (I + G K2)^-1 G and S = (I + G K2)^-1, computed block by
/// block with forward substitution over the Markov blocks (I + G K2 is block
/// lower-triangular Toeplitz, so T and S are too); no dense general inverse is formed.
#[derive(Debug, Clone)]
pub struct Operator {
    /// The state-space model, when the operator was built from one.
    plant: Option<DiscretePlant>,
    n_outputs: usize,
    n_inputs: usize,
    dt: f64,
    n_samples: usize,
    relative_degree: Option<usize>,
    lead: usize,
    k2: Mat<f64>,
    markov: Mat<f64>,
    /// G (N m x N r), built by [`Operator::new`] or on first use.
    g: OnceLock<Mat<f64>>,
    free: Mat<f64>,
    /// [T | -S], N m x (N r + N m), built by [`Operator::new`] or on first use.
    closed: OnceLock<Mat<f64>>,
    /// Markov blocks of T and S, built by [`Operator::new`] or on first use.
    blocks: OnceLock<(Mat<f64>, Mat<f64>)>,
    feedthrough: Mat<f64>,
    feedthrough_inv: Mat<f64>,
    feedthrough_condition: f64,
    unit_kernel_integral: OnceLock<f64>,
    /// sum_{j=1}^{nc-1} ||h_j K2|| of the bounds, computed on first use.
    kappa_k2: OnceLock<f64>,
}

impl Operator {
    /// Builds the operators for `plant` on `n_samples` samples with current-trial gain `k2` (r x m).
    ///
    /// Errors: K2 of the wrong shape or non-finite; no input-output coupling on the horizon
    /// (with `Lead::Auto`); fewer than lead + 1 samples; `I + D K2` singular
    /// (loop sensitivity above [`FEEDTHROUGH_CONDITION_LIMIT`]).
    pub fn new(
        plant: &DiscretePlant,
        n_samples: usize,
        lead: Lead,
        k2: &Mat<f64>,
    ) -> Result<Self, CoreError> {
        let op = Self::new_structured(plant, n_samples, lead, k2)?;
        op.build_dense();
        Ok(op)
    }

    /// Like [`Operator::new`], but builds none of the N x N matrices (G, [T | -S]) nor the
    /// Markov blocks of T and S (O(N^2) work) up front: each is built on its first use.
    /// A kernel that never asks for them ([`crate::kernel::StateSpaceLanes`]) runs with O(N)
    /// memory per operator, so horizons of N = 20,000 and beyond need no N x N buffer.
    pub fn new_structured(
        plant: &DiscretePlant,
        n_samples: usize,
        lead: Lead,
        k2: &Mat<f64>,
    ) -> Result<Self, CoreError> {
        let prepared = prepare(plant, n_samples, lead, k2)?;
        let free = free_response(plant, n_samples);
        let (m, r, dt) = (plant.n_outputs(), plant.n_inputs(), plant.dt());
        Ok(Self::assemble(
            Some(plant.clone()),
            (m, r, dt),
            n_samples,
            k2,
            free,
            prepared,
        ))
    }

    /// The operators of a plant known only by its Markov parameters h_0 = D, h_1, ... (a
    /// measured impulse response): `markov` stacks at least `n_samples` blocks of m x r
    /// (block j = rows j m .. (j+1) m); blocks past `n_samples` are not read. Like
    /// [`Operator::new_structured`], nothing N x N is built until a kernel asks for it.
    ///
    /// The plant has no state: the free response is empty (x0 has length 0) and only the
    /// dense and FFT kernels apply. Errors as [`Operator::new`], and
    /// [`CoreError::MarkovShape`] when `markov` is not a whole number of m x r blocks or has
    /// fewer than `n_samples` of them, or `dt` is not positive and finite.
    pub fn from_markov(
        markov: MatRef<'_, f64>,
        m: usize,
        dt: f64,
        n_samples: usize,
        lead: Lead,
        k2: &Mat<f64>,
    ) -> Result<Self, CoreError> {
        let r = markov.ncols();
        let blocks = markov.nrows().checked_div(m).unwrap_or(0);
        if m == 0 || r == 0 || markov.nrows() % m != 0 || blocks < n_samples {
            return Err(CoreError::MarkovShape {
                rows: markov.nrows(),
                cols: r,
                outputs: m,
                n_samples,
            });
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(CoreError::InvalidSetting {
                field: "dt",
                value: dt.to_string(),
                why: "the sampling step must be positive and finite",
            });
        }
        let markov = markov.subrows(0, n_samples * m).to_owned();
        let prepared = prepare_markov(markov, m, n_samples, lead, k2)?;
        let free = Mat::zeros(n_samples * m, 0);
        Ok(Self::assemble(
            None,
            (m, r, dt),
            n_samples,
            k2,
            free,
            prepared,
        ))
    }

    /// The operator from its validated parts; nothing N x N is built yet. `shape` is (m, r, dt).
    fn assemble(
        plant: Option<DiscretePlant>,
        (n_outputs, n_inputs, dt): (usize, usize, f64),
        n_samples: usize,
        k2: &Mat<f64>,
        free: Mat<f64>,
        p: Prepared,
    ) -> Self {
        Self {
            plant,
            n_outputs,
            n_inputs,
            dt,
            n_samples,
            relative_degree: p.relative_degree,
            lead: p.lead,
            k2: k2.clone(),
            markov: p.markov,
            g: OnceLock::new(),
            free,
            closed: OnceLock::new(),
            blocks: OnceLock::new(),
            feedthrough: p.feedthrough,
            feedthrough_inv: p.feedthrough_inv,
            feedthrough_condition: p.feedthrough_condition,
            unit_kernel_integral: OnceLock::new(),
            kappa_k2: OnceLock::new(),
        }
    }

    /// Builds G and [T | -S] now (what [`Operator::new`] does up front), so that the
    /// operator's [`heap_bytes`](Operator::heap_bytes) counts them before it is shared.
    pub fn build_dense(&self) {
        self.g();
        self.closed_loop_stacked();
    }

    /// Whether any N x N matrix (G or [T | -S]) has been built.
    pub fn dense_built(&self) -> bool {
        self.g.get().is_some() || self.closed.get().is_some()
    }

    /// Approximate heap bytes currently held (the dense matrices only once built).
    pub fn heap_bytes(&self) -> usize {
        let cells = |m: &Mat<f64>| m.nrows() * m.ncols();
        let mut n = cells(&self.markov) + cells(&self.free);
        if let Some(g) = self.g.get() {
            n += cells(g);
        }
        if let Some(c) = self.closed.get() {
            n += cells(c);
        }
        if let Some((t, s)) = self.blocks.get() {
            n += cells(t) + cells(s);
        }
        n * std::mem::size_of::<f64>()
    }

    fn blocks(&self) -> &(Mat<f64>, Mat<f64>) {
        self.blocks.get_or_init(|| {
            closed_loop_blocks(
                self.markov.as_ref(),
                self.n_outputs(),
                self.n_inputs(),
                self.k2.as_ref(),
                self.feedthrough_inv.as_ref(),
            )
        })
    }

    fn closed(&self) -> &Mat<f64> {
        self.closed.get_or_init(|| {
            let (m, r, n) = (self.n_outputs(), self.n_inputs(), self.n_samples);
            let (t_blocks, s_blocks) = self.blocks();
            let t = block_toeplitz_lower(t_blocks.as_ref(), m);
            let s = block_toeplitz_lower(s_blocks.as_ref(), m);
            let nr = n * r;
            let nm = n * m;
            Mat::from_fn(nm, nr + nm, |i, j| {
                if j < nr {
                    t[(i, j)]
                } else {
                    -s[(i, j - nr)]
                }
            })
        })
    }

    /// The discrete state-space plant (`None` for an operator built from Markov parameters).
    pub fn plant(&self) -> Option<&DiscretePlant> {
        self.plant.as_ref()
    }
    /// Number of states n (0 for an operator built from Markov parameters: no free response).
    pub fn n_states(&self) -> usize {
        self.plant.as_ref().map_or(0, DiscretePlant::n_states)
    }
    /// Number of samples N.
    pub fn n_samples(&self) -> usize {
        self.n_samples
    }
    /// Outputs m.
    pub fn n_outputs(&self) -> usize {
        self.n_outputs
    }
    /// Inputs r.
    pub fn n_inputs(&self) -> usize {
        self.n_inputs
    }
    /// Sampling step.
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// The relative degree detected from the Markov parameters (`None`: no coupling).
    pub fn relative_degree(&self) -> Option<usize> {
        self.relative_degree
    }
    /// The lead lam used by the learning terms.
    pub fn lead(&self) -> usize {
        self.lead
    }
    /// The current-trial feedback gain K2 (r x m).
    pub fn k2(&self) -> MatRef<'_, f64> {
        self.k2.as_ref()
    }
    /// Stacked Markov parameters h_0..h_(N-1), (N m) x r.
    pub fn markov(&self) -> MatRef<'_, f64> {
        self.markov.as_ref()
    }
    /// Lifted plant G (N m x N r).
    pub fn g(&self) -> MatRef<'_, f64> {
        self.g
            .get_or_init(|| block_toeplitz_lower(self.markov.as_ref(), self.n_outputs()))
            .as_ref()
    }
    /// Free response O (N m x n).
    pub fn free_response(&self) -> MatRef<'_, f64> {
        self.free.as_ref()
    }
    /// T = (I + G K2)^-1 G (N m x N r).
    pub fn t(&self) -> MatRef<'_, f64> {
        self.closed()
            .as_ref()
            .subcols(0, self.n_samples * self.n_inputs())
    }
    /// S = (I + G K2)^-1 (N m x N m), as a new matrix (the operator stores -S).
    pub fn s(&self) -> Mat<f64> {
        let nr = self.n_samples * self.n_inputs();
        let nm = self.n_samples * self.n_outputs();
        let closed = self.closed();
        Mat::from_fn(nm, nm, |i, j| -closed[(i, nr + j)])
    }
    /// [T | -S] (N m x (N r + N m)): `e = S r - T w = -[T | -S] [w; r]` in one product.
    pub fn closed_loop_stacked(&self) -> MatRef<'_, f64> {
        self.closed().as_ref()
    }
    /// Stacked Markov blocks of T ((N m) x r).
    pub fn t_blocks(&self) -> MatRef<'_, f64> {
        self.blocks().0.as_ref()
    }
    /// Stacked Markov blocks of S ((N m) x m).
    pub fn s_blocks(&self) -> MatRef<'_, f64> {
        self.blocks().1.as_ref()
    }
    /// I + D K2 (m x m).
    pub fn feedthrough(&self) -> MatRef<'_, f64> {
        self.feedthrough.as_ref()
    }
    /// (I + D K2)^-1 (m x m).
    pub fn feedthrough_inv(&self) -> MatRef<'_, f64> {
        self.feedthrough_inv.as_ref()
    }
    /// Loop sensitivity ||(I + D K2)^-1|| (1 + ||D K2||) (infinity norm); see [`FEEDTHROUGH_CONDITION_LIMIT`].
    pub fn feedthrough_condition(&self) -> f64 {
        self.feedthrough_condition
    }

    /// Convergence bounds and spectral radius of `law` on this operator (no continuous integrals).
    pub fn bounds(&self, law: &NormalisedLaw) -> Bounds {
        Bounds::compute(self, law, false)
    }

    /// The view of this operator that the bounds need.
    pub(crate) fn bounds_data(&self) -> crate::bounds::BoundsData<'_> {
        crate::bounds::BoundsData {
            m: self.n_outputs,
            dt: self.dt,
            continuous: self
                .plant
                .as_ref()
                .and_then(DiscretePlant::continuous_source),
            markov: self.markov.as_ref(),
            lead: self.lead,
            k2: self.k2.as_ref(),
            feedthrough: self.feedthrough.as_ref(),
            feedthrough_inv: self.feedthrough_inv.as_ref(),
            unit_kernel_integral: Some(&self.unit_kernel_integral),
            kappa_k2: Some(&self.kappa_k2),
        }
    }
}

/// The Markov parameters, lead and feedthrough shared by [`Operator::new`] and
/// [`Bounds::for_plant`], validated.
pub(crate) struct Prepared {
    pub(crate) markov: Mat<f64>,
    pub(crate) relative_degree: Option<usize>,
    pub(crate) lead: usize,
    pub(crate) feedthrough: Mat<f64>,
    pub(crate) feedthrough_inv: Mat<f64>,
    pub(crate) feedthrough_condition: f64,
}

pub(crate) fn prepare(
    plant: &DiscretePlant,
    n_samples: usize,
    lead: Lead,
    k2: &Mat<f64>,
) -> Result<Prepared, CoreError> {
    // prepare_markov checks K2 and N before the parameters, so errors keep their order.
    let markov = markov_parameters(plant, n_samples);
    prepare_markov(markov, plant.n_outputs(), n_samples, lead, k2)
}

fn check_gain_shape(k2: &Mat<f64>, r: usize, m: usize) -> Result<(), CoreError> {
    if k2.nrows() != r || k2.ncols() != m {
        return Err(CoreError::GainShape {
            gain: "K2",
            rows: k2.nrows(),
            cols: k2.ncols(),
            expected_rows: r,
            expected_cols: m,
        });
    }
    check_finite("K2", k2.as_ref())
}

/// [`prepare`] from stacked Markov blocks (`n_samples` blocks of m x r; D = h_0).
pub(crate) fn prepare_markov(
    markov: Mat<f64>,
    m: usize,
    n_samples: usize,
    lead: Lead,
    k2: &Mat<f64>,
) -> Result<Prepared, CoreError> {
    check_gain_shape(k2, markov.ncols(), m)?;
    if n_samples == 0 {
        return Err(CoreError::HorizonTooShort { n_samples, lead: 0 });
    }
    check_finite("Markov parameters", markov.as_ref())?;
    let relative_degree = relative_degree(markov.as_ref(), m);
    let lead = match lead {
        Lead::Fixed(l) => l,
        Lead::Auto => relative_degree.ok_or(CoreError::NoInputOutputCoupling { n_samples })?,
    };
    if lead >= n_samples {
        return Err(CoreError::HorizonTooShort { n_samples, lead });
    }
    let dk2 = mul(markov_block(markov.as_ref(), m, 0), k2.as_ref());
    let feedthrough = identity_plus(dk2.as_ref());
    let (feedthrough_inv, inv_norm) = inverse_with_norm(feedthrough.as_ref());
    let feedthrough_condition = inv_norm * (1.0 + inf_norm(dk2.as_ref()));
    if feedthrough_condition.is_nan() || feedthrough_condition > FEEDTHROUGH_CONDITION_LIMIT {
        return Err(CoreError::SingularFeedthrough {
            condition: feedthrough_condition,
        });
    }
    Ok(Prepared {
        markov,
        relative_degree,
        lead,
        feedthrough,
        feedthrough_inv,
        feedthrough_condition,
    })
}

/// Block forward substitution for the Markov blocks of T and S.
///
/// With M_0 = I + D K2 and M_j = h_j K2 (j >= 1), (I + G K2) X = Y for block Toeplitz
/// X, Y reduces to x_j = M_0^-1 (y_j - sum_{i=1}^{j} M_i x_{j-i}); Y = G gives T, Y = I gives S.
///
/// O(N^2) in the horizon: the sums are dot products of contiguous sequences (M_i per entry
/// pair, x_j per entry stored in reverse so that x_{j-i} runs forward with i), summed by
/// [`crate::dot::dot`] in a fixed order, so the blocks are the same on every machine.
fn closed_loop_blocks(
    markov: MatRef<'_, f64>,
    m: usize,
    r: usize,
    k2: MatRef<'_, f64>,
    m0_inv: MatRef<'_, f64>,
) -> (Mat<f64>, Mat<f64>) {
    let n = markov.nrows() / m;
    let w = r + m;
    // mk[a m + b][i] = entry (a, b) of h_i K2.
    let mkm = mul(markov, k2);
    let k2_zero = (0..k2.ncols()).all(|j| (0..k2.nrows()).all(|i| k2[(i, j)] == 0.0));
    let mk: Vec<Vec<f64>> = (0..m * m)
        .map(|ab| (0..n).map(|i| mkm[(i * m + ab / m, ab % m)]).collect())
        .collect();
    // xr[b w + c][n - 1 - j] = entry (b, c) of x_j = [t_j | s_j].
    let mut xr: Vec<Vec<f64>> = vec![vec![0.0; n]; m * w];
    let mut acc = vec![0.0; m * w];
    for j in 0..n {
        for a in 0..m {
            for c in 0..r {
                acc[a * w + c] = markov[(j * m + a, c)];
            }
            for c in 0..m {
                acc[a * w + r + c] = if j == 0 && a == c { 1.0 } else { 0.0 };
            }
        }
        if !k2_zero && j > 0 {
            // sum_{i=1}^{j} M_i x_{j-i}: M_i for i in 1..=j against x_{j-1}, ..., x_0,
            // which sit at xr[n - j .. n].
            for a in 0..m {
                for c in 0..w {
                    let mut sum = 0.0;
                    for b in 0..m {
                        sum += crate::dot::dot(&mk[a * m + b][1..=j], &xr[b * w + c][n - j..]);
                    }
                    acc[a * w + c] -= sum;
                }
            }
        }
        for a in 0..m {
            for c in 0..w {
                let mut v = 0.0;
                for b in 0..m {
                    v += m0_inv[(a, b)] * acc[b * w + c];
                }
                xr[a * w + c][n - 1 - j] = v;
            }
        }
    }
    let t = Mat::from_fn(n * m, r, |i, c| xr[(i % m) * w + c][n - 1 - i / m]);
    let s = Mat::from_fn(n * m, m, |i, c| xr[(i % m) * w + r + c][n - 1 - i / m]);
    (t, s)
}
