//! Convergence bounds (ilc-math.md §5) and the exact spectral radius of the trial recursion.
//!
//! Notation: lam = lead, N samples, h_j the Markov blocks, ĥ_j = h_(lam+j) the blocks the
//! shifted learning terms see, nc = N - lam controllable samples. On the controllable
//! samples the trial recursion is
//!
//! ```text
//! (I + G K2) e_{k+1} = (I - Q) e_k - P e_{k-1}
//! ```
//!
//! with Q, P block lower-triangular Toeplitz: q_j = ĥ_j K1 + (ĥ_j - ĥ_(j-1)) Kd / dt
//! (ĥ_(-1) = 0; Kd only for PD), p_j = ĥ_j Ld1. For lam = 0 this is the publication's
//! Theorem 1 setting; for lam > 0 it is the natural extension to the controllable samples
//! (exact when the error on the first lam samples is zero). All norms are the induced
//! infinity norm.
//!
//! - `rho_minus` = 1 / ||(I + h_0 K2)^-1|| - sum_{j=1}^{nc-1} ||h_j K2||  (valid lower bound)
//! - `rho_minus_paper` = ||I + h_0 K2|| - same sum (as printed; equal for SISO)
//! - `rho_1` = ||p_0|| + sum_{j>=1} ||p_j||,  `rho_2` = ||I - q_0|| + sum_{j>=1} ||q_j||
//! - `rho_bar` = (rho_1 + rho_2) / rho_minus; `rho_bar_paper` uses the printed K1 = Lp1 + Ld1 + Ld2
//!   and the printed rho_minus.

use crate::dense::{identity_minus, inf_norm, mul};
use crate::error::CoreError;
use crate::expm::expm;
use crate::law::{Law, NormalisedLaw};
use crate::markov::markov_block;
use crate::operator::{prepare, Lead, Operator};
use crate::plant::DiscretePlant;
use crate::quadrature::integrate;
use faer::{Mat, MatRef};

/// What the bounds read: Markov blocks, lead, K2 and the feedthrough I + D K2.
pub(crate) struct BoundsData<'a> {
    /// Outputs m (rows of each Markov block).
    pub(crate) m: usize,
    /// Sampling step.
    pub(crate) dt: f64,
    /// The continuous plant a ZOH plant came from (for the continuous integrals).
    pub(crate) continuous: Option<&'a crate::ContinuousPlant>,
    pub(crate) markov: MatRef<'a, f64>,
    pub(crate) lead: usize,
    pub(crate) k2: MatRef<'a, f64>,
    pub(crate) feedthrough: MatRef<'a, f64>,
    pub(crate) feedthrough_inv: MatRef<'a, f64>,
    /// Cache of int_0^T |C e^(At) B| dt for SISO continuous sources (per operator).
    pub(crate) unit_kernel_integral: Option<&'a std::sync::OnceLock<f64>>,
    /// Cache of kappa_k2, which depends only on the operator (Markov blocks, lead, K2).
    pub(crate) kappa_k2: Option<&'a std::sync::OnceLock<f64>>,
}

/// All bound quantities of one (operator, law).
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    /// Lead lam the bounds were computed for.
    pub lead: usize,
    /// Discrete kernel norm of the feedback term, sum_{j=1}^{nc-1} ||h_j K2||.
    pub kappa_k2: f64,
    /// sum_{j=1}^{nc-1} ||ĥ_j K1||.
    pub kappa_k1: f64,
    /// sum_{j=1}^{nc-1} ||ĥ_j Ld1||.
    pub kappa_ld1: f64,
    /// Valid lower bound 1/||(I + D K2)^-1|| - kappa_k2 (must be > 0).
    pub rho_minus: f64,
    /// As printed: ||I + D K2|| - kappa_k2 (equals `rho_minus` for SISO).
    pub rho_minus_paper: f64,
    /// ||ĥ_0 Ld1|| + kappa_ld1.
    pub rho_1: f64,
    /// ||I - q_0|| + sum ||q_j|| with the re-derived K1 = Lp1 - Ld1 + Ld2.
    pub rho_2: f64,
    /// rho_2 with the printed K1 = Lp1 + Ld1 + Ld2.
    pub rho_2_paper: f64,
    /// (rho_1 + rho_2) / rho_minus; +inf when rho_minus <= 0.
    pub rho_bar: f64,
    /// (rho_1 + rho_2_paper) / rho_minus_paper; +inf when rho_minus_paper <= 0.
    pub rho_bar_paper: f64,
    /// rho_minus > 0 and rho_bar < 1: the sufficient condition holds.
    pub theorem_holds: bool,
    /// The same with the printed quantities.
    pub theorem_holds_paper: bool,
    /// P-type Lp condition with gain Lp1: ||I - ĥ_0 Lp1|| + sum_{j>=1} ||ĥ_j Lp1|| (< 1: monotone).
    pub rho_p_type: f64,
    /// Classical lambda-norm condition ||I - ĥ_0 Lp1|| (< 1: asymptotic convergence of P-type).
    pub lambda_condition: f64,
    /// PD-type law only: the discrete condition ||I - q_0|| + sum ||q_j|| (= rho_2 for PD).
    pub rho_pd: Option<f64>,
    /// PD-type law on a continuous plant: Note 2's ||I - C B Ld|| + int_0^T ||C e^(A t)(A B Ld + B Lp)|| dt.
    pub pd_note2_continuous: Option<f64>,
    /// Continuous plants: int_0^T ||C e^(A t) B K2|| dt (adaptive quadrature), T = (N - 1) dt.
    pub kappa_k2_continuous: Option<f64>,
    /// Continuous plants: int_0^T ||C e^(A t) B K1|| dt.
    pub kappa_k1_continuous: Option<f64>,
    /// Continuous plants: int_0^T ||C e^(A t) B Ld1|| dt.
    pub kappa_ld1_continuous: Option<f64>,
    /// max |mu| over the roots of det((I + D K2) mu^2 - (I - q_0) mu + p_0) = 0: the exact
    /// asymptotic convergence rate of the trial recursion on the controllable samples.
    pub spectral_radius: f64,
}

impl Bounds {
    /// Bounds that could not be computed (all NaN / false / None), for rejected jobs.
    pub fn unavailable() -> Self {
        Self {
            lead: 0,
            kappa_k2: f64::NAN,
            kappa_k1: f64::NAN,
            kappa_ld1: f64::NAN,
            rho_minus: f64::NAN,
            rho_minus_paper: f64::NAN,
            rho_1: f64::NAN,
            rho_2: f64::NAN,
            rho_2_paper: f64::NAN,
            rho_bar: f64::NAN,
            rho_bar_paper: f64::NAN,
            theorem_holds: false,
            theorem_holds_paper: false,
            rho_p_type: f64::NAN,
            lambda_condition: f64::NAN,
            rho_pd: None,
            pd_note2_continuous: None,
            kappa_k2_continuous: None,
            kappa_k1_continuous: None,
            kappa_ld1_continuous: None,
            spectral_radius: f64::NAN,
        }
    }

    /// Computes every bound of `law` on `op`; with `continuous`, also the continuous
    /// integrals when the plant came from [`crate::ContinuousPlant::zoh`].
    pub fn compute(op: &Operator, law: &NormalisedLaw, continuous: bool) -> Self {
        Self::from_data(&op.bounds_data(), law, continuous)
    }

    /// The bounds without building the lifted operators (O(N) Markov blocks only): for
    /// bound-only gain maps and long horizons. Errors as [`Operator::new`].
    pub fn for_plant(
        plant: &DiscretePlant,
        n_samples: usize,
        lead: Lead,
        law: &NormalisedLaw,
        continuous: bool,
    ) -> Result<Self, CoreError> {
        let p = prepare(plant, n_samples, lead, &law.k2)?;
        let data = BoundsData {
            m: plant.n_outputs(),
            dt: plant.dt(),
            continuous: plant.continuous_source(),
            markov: p.markov.as_ref(),
            lead: p.lead,
            k2: law.k2.as_ref(),
            feedthrough: p.feedthrough.as_ref(),
            feedthrough_inv: p.feedthrough_inv.as_ref(),
            unit_kernel_integral: None,
            kappa_k2: None,
        };
        Ok(Self::from_data(&data, law, continuous))
    }

    fn from_data(op: &BoundsData<'_>, law: &NormalisedLaw, continuous: bool) -> Self {
        let mut out = match siso_markov(op, law) {
            Some(h) => Self::discrete_siso(op, h, law),
            None => Self::discrete_general(op, law),
        };
        if continuous {
            out.add_continuous(op, law);
        }
        out
    }

    /// kappa_k2 = sum_{j=1}^{nc-1} ||h_j K2|| through the operator's cache when it has one.
    fn kappa_k2(op: &BoundsData<'_>, compute: impl FnOnce() -> f64) -> f64 {
        match op.kappa_k2 {
            Some(cell) => *cell.get_or_init(compute),
            None => compute(),
        }
    }

    /// The discrete bounds (continuous integrals `None`) for any m x r plant.
    fn discrete_general(op: &BoundsData<'_>, law: &NormalisedLaw) -> Self {
        let m = op.m;
        let n = op.markov.nrows() / m;
        let lam = op.lead;
        let nc = n - lam;
        let dt = op.dt;
        let markov = op.markov;
        let hat = |j: usize| markov_block(markov, m, lam + j);

        let kappa_k2 = Self::kappa_k2(op, || {
            (1..nc)
                .map(|j| prod_norm(markov_block(markov, m, j), op.k2, None))
                .sum()
        });
        let kappa_of =
            |k: MatRef<'_, f64>| -> f64 { (1..nc).map(|j| prod_norm(hat(j), k, None)).sum() };
        let kappa_k1 = kappa_of(law.k1.as_ref());
        let kappa_ld1 = kappa_of(law.ld1.as_ref());

        let inv_norm = inf_norm(op.feedthrough_inv);
        let rho_minus = 1.0 / inv_norm - kappa_k2;
        let rho_minus_paper = inf_norm(op.feedthrough) - kappa_k2;
        let rho_1 = prod_norm(hat(0), law.ld1.as_ref(), None) + kappa_ld1;

        // The e_k operator Q: blocks q_j = ĥ_j (K1 + Kd/dt) - ĥ_(j-1) Kd/dt (ĥ_(-1) = 0).
        let kd_dt = law
            .kd
            .as_ref()
            .map(|kd| Mat::from_fn(kd.nrows(), kd.ncols(), |a, b| kd[(a, b)] / dt));
        let rho_2_of = |k1: &Mat<f64>| -> (f64, Mat<f64>) {
            let ka = match &kd_dt {
                Some(kd) => Mat::from_fn(k1.nrows(), k1.ncols(), |a, b| k1[(a, b)] + kd[(a, b)]),
                None => k1.clone(),
            };
            let kb = kd_dt
                .as_ref()
                .map(|kd| Mat::from_fn(kd.nrows(), kd.ncols(), |a, b| -kd[(a, b)]));
            let q0 = mul(hat(0), ka.as_ref());
            let head = inf_norm(identity_minus(q0.as_ref()).as_ref());
            let tail: f64 = (1..nc)
                .map(|j| {
                    prod_norm(
                        hat(j),
                        ka.as_ref(),
                        kb.as_ref().map(|kb| (hat(j - 1), kb.as_ref())),
                    )
                })
                .sum();
            (head + tail, q0)
        };
        let (rho_2, q0) = rho_2_of(&law.k1);
        let (rho_2_paper, _) = rho_2_of(&law.k1_paper);
        let lambda_condition =
            inf_norm(identity_minus(mul(hat(0), law.lp1.as_ref()).as_ref()).as_ref());
        let p0 = mul(hat(0), law.ld1.as_ref());
        let spectral_radius = spectral_radius(
            op.feedthrough,
            identity_minus(q0.as_ref()).as_ref(),
            p0.as_ref(),
        );
        Self::assemble(
            law,
            Discrete {
                lead: lam,
                kappa_k2,
                kappa_k1,
                kappa_ld1,
                kappa_lp1: kappa_of(law.lp1.as_ref()),
                rho_minus,
                rho_minus_paper,
                rho_1,
                rho_2,
                rho_2_paper,
                lambda_condition,
                spectral_radius,
            },
        )
    }

    /// The bounds from the discrete quantities of either path: the ratios rho_bar, the
    /// theorem's condition, the P-type and PD-type conditions (continuous integrals `None`).
    fn assemble(law: &NormalisedLaw, d: Discrete) -> Self {
        let ratio = |num: f64, den: f64| if den > 0.0 { num / den } else { f64::INFINITY };
        let rho_bar = ratio(d.rho_1 + d.rho_2, d.rho_minus);
        let rho_bar_paper = ratio(d.rho_1 + d.rho_2_paper, d.rho_minus_paper);
        Self {
            lead: d.lead,
            kappa_k2: d.kappa_k2,
            kappa_k1: d.kappa_k1,
            kappa_ld1: d.kappa_ld1,
            rho_minus: d.rho_minus,
            rho_minus_paper: d.rho_minus_paper,
            rho_1: d.rho_1,
            rho_2: d.rho_2,
            rho_2_paper: d.rho_2_paper,
            rho_bar,
            rho_bar_paper,
            theorem_holds: d.rho_minus > 0.0 && rho_bar < 1.0,
            theorem_holds_paper: d.rho_minus_paper > 0.0 && rho_bar_paper < 1.0,
            rho_p_type: d.lambda_condition + d.kappa_lp1,
            lambda_condition: d.lambda_condition,
            rho_pd: (law.law == Law::PdType).then_some(d.rho_2),
            pd_note2_continuous: None,
            kappa_k2_continuous: None,
            kappa_k1_continuous: None,
            kappa_ld1_continuous: None,
            spectral_radius: d.spectral_radius,
        }
    }

    /// The discrete bounds of a SISO plant (m = r = 1) from the Markov parameters `h`
    /// (h_0..h_(N-1), contiguous): the same sums as [`Bounds::discrete_general`] in the same
    /// order with the same operations, so every value is bit-identical, but as scalar loops
    /// (one fused pass for the five lead-shifted sums) instead of 1 x 1 matrix products.
    fn discrete_siso(op: &BoundsData<'_>, h: &[f64], law: &NormalisedLaw) -> Self {
        let lam = op.lead;
        let nc = h.len() - lam;
        let dt = op.dt;
        let hat = &h[lam..];
        let k2 = op.k2[(0, 0)];
        // The empty sum of `Iterator::sum` (its start value), so nc = 1 matches too.
        let zero: f64 = std::iter::empty::<f64>().sum();
        let kappa_k2 = Self::kappa_k2(op, || (1..nc).map(|j| (h[j] * k2).abs()).sum());

        let (k1, ld1, lp1, k1p) = (
            law.k1[(0, 0)],
            law.ld1[(0, 0)],
            law.lp1[(0, 0)],
            law.k1_paper[(0, 0)],
        );
        // q_j = ĥ_j ka + ĥ_(j-1) kb (kb only for PD), as `prod_norm` adds them.
        let kd_dt = law.kd.as_ref().map(|kd| kd[(0, 0)] / dt);
        let (ka, kap) = match kd_dt {
            Some(kd) => (k1 + kd, k1p + kd),
            None => (k1, k1p),
        };
        let mut kappa_k1 = zero;
        let mut kappa_ld1 = zero;
        let mut kappa_lp1 = zero;
        let mut tail = zero;
        let mut tail_paper = zero;
        match kd_dt {
            Some(kd) => {
                let kb = -kd;
                for j in 1..nc {
                    let (hj, hp) = (hat[j], hat[j - 1]);
                    kappa_k1 += (hj * k1).abs();
                    kappa_ld1 += (hj * ld1).abs();
                    kappa_lp1 += (hj * lp1).abs();
                    tail += (hj * ka + hp * kb).abs();
                    tail_paper += (hj * kap + hp * kb).abs();
                }
            }
            None => {
                for &hj in &hat[1..nc] {
                    kappa_k1 += (hj * k1).abs();
                    kappa_ld1 += (hj * ld1).abs();
                    kappa_lp1 += (hj * lp1).abs();
                    tail_paper += (hj * kap).abs();
                }
                // Without Kd, q_j = ĥ_j K1: the tail is kappa_k1 term for term.
                tail = kappa_k1;
            }
        }

        let rho_minus = 1.0 / inf_norm(op.feedthrough_inv) - kappa_k2;
        let rho_minus_paper = inf_norm(op.feedthrough) - kappa_k2;
        let h0 = hat[0];
        let p0 = h0 * ld1;
        let rho_1 = p0.abs() + kappa_ld1;
        let q0 = h0 * ka;
        let rho_2 = (1.0 - q0).abs() + tail;
        let rho_2_paper = (1.0 - h0 * kap).abs() + tail_paper;
        let lambda_condition = (1.0 - h0 * lp1).abs();
        let spectral_radius = quadratic_max_root(op.feedthrough[(0, 0)], 1.0 - q0, p0);
        Self::assemble(
            law,
            Discrete {
                lead: lam,
                kappa_k2,
                kappa_k1,
                kappa_ld1,
                kappa_lp1,
                rho_minus,
                rho_minus_paper,
                rho_1,
                rho_2,
                rho_2_paper,
                lambda_condition,
                spectral_radius,
            },
        )
    }

    /// Adds the continuous integrals when the plant came from [`crate::ContinuousPlant::zoh`].
    fn add_continuous(&mut self, op: &BoundsData<'_>, law: &NormalisedLaw) {
        let out = self;
        let m = op.m;
        let n = op.markov.nrows() / m;
        let dt = op.dt;
        {
            if let Some(cp) = op.continuous {
                let horizon = (n - 1) as f64 * dt;
                // SISO: ||C e^(At) B K|| = |K| |C e^(At) B|, one integral (cached per operator).
                let siso = cp.n_inputs() == 1 && cp.n_outputs() == 1;
                let unit = || kernel_integral(cp.a(), cp.c(), cp.b(), horizon);
                let base = if siso {
                    Some(match op.unit_kernel_integral {
                        Some(cell) => *cell.get_or_init(unit),
                        None => unit(),
                    })
                } else {
                    None
                };
                let kc = |k: MatRef<'_, f64>| match base {
                    Some(b) => b * k[(0, 0)].abs(),
                    None => continuous_kappa(cp.a(), cp.b(), cp.c(), k, horizon),
                };
                out.kappa_k2_continuous = Some(kc(op.k2));
                out.kappa_k1_continuous = Some(kc(law.k1.as_ref()));
                out.kappa_ld1_continuous = Some(kc(law.ld1.as_ref()));
                if law.law == Law::PdType {
                    out.pd_note2_continuous = Some(pd_note2(cp.a(), cp.b(), cp.c(), law, horizon));
                }
            }
        }
    }
}

/// The Markov parameters as one contiguous slice when the plant and every gain are 1 x 1
/// (the SISO fast path of [`Bounds::from_data`] applies).
fn siso_markov<'a>(op: &BoundsData<'a>, law: &NormalisedLaw) -> Option<&'a [f64]> {
    let one = |k: MatRef<'_, f64>| k.nrows() == 1 && k.ncols() == 1;
    let gains = [&law.k1, &law.ld1, &law.lp1, &law.k1_paper];
    if op.markov.ncols() != 1
        || op.m != 1
        || !one(op.k2)
        || !one(op.feedthrough)
        || !one(op.feedthrough_inv)
        || !gains.iter().all(|k| one(k.as_ref()))
        || !law.kd.as_ref().is_none_or(|kd| one(kd.as_ref()))
    {
        return None;
    }
    op.markov
        .col(0)
        .try_as_col_major()
        .map(|c| c.as_slice())
        .filter(|h| h.len() > op.lead)
}

/// The discrete quantities both bound paths compute; [`Bounds::assemble`] derives the rest.
struct Discrete {
    lead: usize,
    kappa_k2: f64,
    kappa_k1: f64,
    kappa_ld1: f64,
    /// sum_{j>=1} ||ĥ_j Lp1||, for the P-type condition.
    kappa_lp1: f64,
    rho_minus: f64,
    rho_minus_paper: f64,
    rho_1: f64,
    rho_2: f64,
    rho_2_paper: f64,
    lambda_condition: f64,
    spectral_radius: f64,
}

/// ||h k + h2 k2||_inf for small blocks, without allocating (`extra` = (h2, k2)).
fn prod_norm(
    h: MatRef<'_, f64>,
    k: MatRef<'_, f64>,
    extra: Option<(MatRef<'_, f64>, MatRef<'_, f64>)>,
) -> f64 {
    let mut best = 0.0_f64;
    for a in 0..h.nrows() {
        let mut row = 0.0;
        for b in 0..k.ncols() {
            let mut v = 0.0;
            for l in 0..h.ncols() {
                v += h[(a, l)] * k[(l, b)];
            }
            if let Some((h2, k2)) = extra {
                for l in 0..h2.ncols() {
                    v += h2[(a, l)] * k2[(l, b)];
                }
            }
            row += v.abs();
        }
        if row > best || row.is_nan() {
            best = row;
        }
    }
    best
}

/// int_0^T ||C e^(A t) B K||_inf dt by adaptive Gauss–Kronrod quadrature (relative tolerance 1e-10).
pub fn continuous_kappa(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    k: MatRef<'_, f64>,
    horizon: f64,
) -> f64 {
    let bk = mul(b, k);
    kernel_integral(a, c, bk.as_ref(), horizon)
}

/// int_0^T ||C e^(A t) M|| dt.
fn kernel_integral(
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    mm: MatRef<'_, f64>,
    horizon: f64,
) -> f64 {
    let n = a.nrows();
    let f = |t: f64| {
        let at = Mat::from_fn(n, n, |i, j| a[(i, j)] * t);
        match expm(at.as_ref()) {
            Ok(e) => inf_norm(mul(mul(c, e.as_ref()).as_ref(), mm).as_ref()),
            Err(_) => f64::INFINITY,
        }
    };
    integrate(f, 0.0, horizon, 1e-14, 1e-10).value
}

/// The publication's Note 2: ||I - C B Ld|| + int_0^T ||C e^(A t)(A B Ld + B Lp)|| dt.
fn pd_note2(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    law: &NormalisedLaw,
    horizon: f64,
) -> f64 {
    let ld = law
        .kd
        .clone()
        .unwrap_or_else(|| Mat::zeros(law.k1.nrows(), law.k1.ncols()));
    let cbld = mul(mul(c, b).as_ref(), ld.as_ref());
    let head = inf_norm(identity_minus(cbld.as_ref()).as_ref());
    let abld = mul(mul(a, b).as_ref(), ld.as_ref());
    let blp = mul(b, law.k1.as_ref());
    let mm = Mat::from_fn(abld.nrows(), abld.ncols(), |i, j| {
        abld[(i, j)] + blp[(i, j)]
    });
    head + kernel_integral(a, c, mm.as_ref(), horizon)
}

/// max |mu| over det(m0 mu^2 - alpha mu + beta) = 0 (all m x m).
///
/// SISO: the quadratic's roots in closed form; MIMO: eigenvalues of the 2m x 2m block
/// companion [[m0^-1 alpha, -m0^-1 beta], [I, 0]]. NaN if the eigen solver fails.
pub fn spectral_radius(m0: MatRef<'_, f64>, alpha: MatRef<'_, f64>, beta: MatRef<'_, f64>) -> f64 {
    let m = m0.nrows();
    if m == 1 {
        return quadratic_max_root(m0[(0, 0)], alpha[(0, 0)], beta[(0, 0)]);
    }
    let a = crate::dense::solve(m0, alpha);
    let b = crate::dense::solve(m0, beta);
    let comp = Mat::from_fn(2 * m, 2 * m, |i, j| match (i < m, j < m) {
        (true, true) => a[(i, j)],
        (true, false) => -b[(i, j - m)],
        (false, true) => {
            if i - m == j {
                1.0
            } else {
                0.0
            }
        }
        (false, false) => 0.0,
    });
    match comp.eigenvalues() {
        Ok(ev) => ev.iter().map(|z| z.re.hypot(z.im)).fold(0.0, f64::max),
        Err(_) => f64::NAN,
    }
}

/// Largest |mu| among the roots of a mu^2 - b mu + c = 0 (a != 0).
pub fn quadratic_max_root(a: f64, b: f64, c: f64) -> f64 {
    let (r1, r2) = quadratic_roots(a, b, c);
    r1.0.hypot(r1.1).max(r2.0.hypot(r2.1))
}

/// Roots (re, im) of a mu^2 - b mu + c = 0, computed without cancellation.
pub fn quadratic_roots(a: f64, b: f64, c: f64) -> ((f64, f64), (f64, f64)) {
    let disc = b * b - 4.0 * a * c;
    if disc >= 0.0 {
        let s = disc.sqrt();
        let q = 0.5 * (b + b.signum() * s);
        if q == 0.0 {
            return ((0.0, 0.0), (0.0, 0.0));
        }
        let r1 = q / a;
        let r2 = c / q;
        ((r1, 0.0), (r2, 0.0))
    } else {
        let re = b / (2.0 * a);
        let im = (-disc).sqrt() / (2.0 * a);
        ((re, im), (re, -im))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::Gains;
    use proptest::prelude::*;

    /// Every field of two bounds, as bits (NaN payloads included).
    fn bits(b: &Bounds) -> Vec<Option<u64>> {
        let f = |x: f64| Some(x.to_bits());
        let o = |x: Option<f64>| x.map(f64::to_bits);
        vec![
            Some(b.lead as u64),
            f(b.kappa_k2),
            f(b.kappa_k1),
            f(b.kappa_ld1),
            f(b.rho_minus),
            f(b.rho_minus_paper),
            f(b.rho_1),
            f(b.rho_2),
            f(b.rho_2_paper),
            f(b.rho_bar),
            f(b.rho_bar_paper),
            Some(b.theorem_holds as u64),
            Some(b.theorem_holds_paper as u64),
            f(b.rho_p_type),
            f(b.lambda_condition),
            o(b.rho_pd),
            o(b.pd_note2_continuous),
            o(b.kappa_k2_continuous),
            o(b.kappa_k1_continuous),
            o(b.kappa_ld1_continuous),
            f(b.spectral_radius),
        ]
    }

    const LAWS: [Law; 4] = [Law::Fast, Law::OpenLoopDifference, Law::PType, Law::PdType];

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// The SISO fast path equals the general 1 x 1 matrix path bit for bit, and so does
        /// the operator's cached kappa_k2 (random plants with n <= 3 states, leads 0-2,
        /// every law).
        #[test]
        fn siso_fast_path_is_bit_identical(
            n_states in 1usize..=3,
            entries in proptest::collection::vec(-1.5f64..1.5, 16),
            d in prop_oneof![Just(0.0), -2.0f64..2.0],
            dt in 0.001f64..0.5,
            n_samples in 1usize..60,
            lead in 0usize..=2,
            law_index in 0usize..4,
            gains in proptest::collection::vec(-3.0f64..3.0, 4),
            zero_gain in 0usize..6,
        ) {
            let mut e = entries.into_iter();
            let mut next = || e.next().unwrap_or(0.5);
            let a: Vec<Vec<f64>> =
                (0..n_states).map(|_| (0..n_states).map(|_| 0.6 * next()).collect()).collect();
            let b: Vec<Vec<f64>> = (0..n_states).map(|_| vec![next()]).collect();
            let c = vec![(0..n_states).map(|_| next()).collect::<Vec<f64>>()];
            let plant = DiscretePlant::from_rows(&a, &b, &c, &[vec![d]], dt).unwrap();
            let mut g = gains.clone();
            if zero_gain < 4 {
                g[zero_gain] = 0.0;
            }
            let law = LAWS[law_index]
                .normalise(&Gains::scalars(g[0], g[1], g[2], g[3]), 1, 1)
                .unwrap();
            let Ok(op) = Operator::new_structured(&plant, n_samples, Lead::Fixed(lead), &law.k2)
            else {
                return Ok(());
            };
            let mut data = op.bounds_data();
            data.kappa_k2 = None;
            let h = siso_markov(&data, &law).expect("a SISO operator takes the fast path");
            let fast = Bounds::discrete_siso(&data, h, &law);
            let general = Bounds::discrete_general(&data, &law);
            prop_assert_eq!(bits(&fast), bits(&general), "fast {:?}\ngeneral {:?}", fast, general);
            // Through the operator (cached kappa_k2), twice.
            prop_assert_eq!(bits(&op.bounds(&law)), bits(&general));
            prop_assert_eq!(bits(&op.bounds(&law)), bits(&general));
        }
    }

    /// A MIMO operator never takes the SISO path.
    #[test]
    fn mimo_takes_the_general_path() {
        let plant = DiscretePlant::from_rows(
            &[vec![0.5, 0.0], vec![0.1, 0.3]],
            &[vec![1.0, 0.0], vec![0.0, 1.0]],
            &[vec![1.0, 0.0], vec![0.0, 1.0]],
            &[vec![0.0, 0.0], vec![0.0, 0.0]],
            0.1,
        )
        .unwrap();
        let law = Law::Fast
            .normalise(&Gains::scalars(0.5, 0.1, 0.0, 0.0), 2, 2)
            .unwrap();
        let op = Operator::new_structured(&plant, 20, Lead::Auto, &law.k2).unwrap();
        assert!(siso_markov(&op.bounds_data(), &law).is_none());
        assert_eq!(
            bits(&op.bounds(&law)),
            bits(&Bounds::discrete_general(&op.bounds_data(), &law))
        );
    }
}
