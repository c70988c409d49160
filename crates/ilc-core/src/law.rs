//! Learning laws and their normalised form.
//!
//! Every named law maps to the normalised update the kernels see:
//!
//! ```text
//! u_{k+1} = u_k + Ld1 S e_{k-1} + K1 S e_k + Kd S Δ e_k + K2 e_{k+1}
//! ```
//!
//! where S is the lead shift ((S e)(i) = e(i + lam), zero past the horizon), Δ the
//! backward difference ((Δ e)(i) = (e(i) - e(i-1)) / dt with e(-1) := 0) and the
//! current-trial term K2 e_{k+1} is never shifted.

use crate::error::CoreError;
use faer::Mat;

/// A named learning law (the publication's eqs. 3, 4, 5 and the PD-type law).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Law {
    /// The fast law (eq. 3): `u_{k+1} = u_k + Lp1 e_k + Ld1 (e_{k-1} - e_k) + Lp2 e_{k+1} + Ld2 (e_k - e_{k+1})`.
    Fast,
    /// The open-loop difference law (eq. 4): the fast law with Lp2 = Ld2 = 0.
    OpenLoopDifference,
    /// The classical P-type law (eq. 5): `u_{k+1} = u_k + Lp1 e_k`.
    PType,
    /// The PD-type law `u_{k+1} = u_k + Lp e_k + Ld (d/dt) e_k`, with Lp = `lp1`, Ld = `ld1`
    /// and the derivative taken as the backward difference of the lead-shifted error
    /// (for lam = 1: (e(i+1) - e(i)) / dt, the derivative at the sample the input reaches first).
    PdType,
}

impl Law {
    /// Stable lower-case name (`"fast"`, `"open-loop-difference"`, `"p-type"`, `"pd-type"`).
    pub fn name(&self) -> &'static str {
        match self {
            Law::Fast => "fast",
            Law::OpenLoopDifference => "open-loop-difference",
            Law::PType => "p-type",
            Law::PdType => "pd-type",
        }
    }

    /// Normalises named gains for a plant with `m` outputs and `r` inputs.
    ///
    /// Gains a law does not use are ignored (so one gain grid can drive several laws):
    /// P-type uses Lp1; open-loop difference Lp1, Ld1; PD-type Lp1 (as Lp) and Ld1 (as Ld);
    /// the fast law all four.
    pub fn normalise(&self, gains: &Gains, m: usize, r: usize) -> Result<NormalisedLaw, CoreError> {
        // Validated views (no matrix is built for a scalar gain, none is copied for a
        // matrix gain): every output matrix is allocated once, straight from the gains.
        let lp1 = gains.lp1.checked("Lp1", m, r)?;
        let ld1 = gains.ld1.checked("Ld1", m, r)?;
        let lp2 = gains.lp2.checked("Lp2", m, r)?;
        let ld2 = gains.ld2.checked("Ld2", m, r)?;
        let zero = || Mat::<f64>::zeros(r, m);
        let of = |g: GainView<'_>| Mat::from_fn(r, m, |i, j| g.get(i, j));
        let comb = |terms: &[(f64, GainView<'_>)]| {
            Mat::from_fn(r, m, |i, j| {
                terms.iter().map(|(c, g)| c * g.get(i, j)).sum::<f64>()
            })
        };
        let out = match self {
            Law::Fast => NormalisedLaw {
                law: *self,
                ld1: of(ld1),
                k1: comb(&[(1.0, lp1), (-1.0, ld1), (1.0, ld2)]),
                kd: None,
                k2: comb(&[(1.0, lp2), (-1.0, ld2)]),
                k1_paper: comb(&[(1.0, lp1), (1.0, ld1), (1.0, ld2)]),
                lp1: of(lp1),
            },
            Law::OpenLoopDifference => NormalisedLaw {
                law: *self,
                ld1: of(ld1),
                k1: comb(&[(1.0, lp1), (-1.0, ld1)]),
                kd: None,
                k2: zero(),
                k1_paper: comb(&[(1.0, lp1), (1.0, ld1)]),
                lp1: of(lp1),
            },
            Law::PType => NormalisedLaw {
                law: *self,
                ld1: zero(),
                k1: of(lp1),
                kd: None,
                k2: zero(),
                k1_paper: of(lp1),
                lp1: of(lp1),
            },
            Law::PdType => NormalisedLaw {
                law: *self,
                ld1: zero(),
                k1: of(lp1),
                kd: Some(of(ld1)),
                k2: zero(),
                k1_paper: of(lp1),
                lp1: of(lp1),
            },
        };
        Ok(out)
    }
}

/// A validated gain as [`Gain::to_matrix`] would build it, read entry by entry.
#[derive(Clone, Copy)]
enum GainView<'a> {
    /// `g I` (or zero).
    Scalar(f64),
    /// The gain's own r x m matrix.
    Matrix(&'a Mat<f64>),
}

impl GainView<'_> {
    fn get(&self, i: usize, j: usize) -> f64 {
        match self {
            GainView::Scalar(g) => {
                if i == j {
                    *g
                } else {
                    0.0
                }
            }
            GainView::Matrix(k) => k[(i, j)],
        }
    }
}

/// One gain: a scalar (that multiple of the identity, needs r = m) or an r x m matrix.
#[derive(Debug, Clone, PartialEq)]
pub enum Gain {
    /// `g I` (r = m), or the zero matrix when g = 0 for any r, m.
    Scalar(f64),
    /// An r x m matrix (inputs x outputs).
    Matrix(Mat<f64>),
}

impl Gain {
    /// The gain as an r x m matrix, validated.
    pub fn to_matrix(&self, name: &'static str, m: usize, r: usize) -> Result<Mat<f64>, CoreError> {
        Ok(match self.checked(name, m, r)? {
            GainView::Scalar(g) => Mat::from_fn(r, m, |i, j| if i == j { g } else { 0.0 }),
            GainView::Matrix(k) => k.clone(),
        })
    }

    /// The checks of [`Gain::to_matrix`], without building the matrix.
    fn checked(&self, name: &'static str, m: usize, r: usize) -> Result<GainView<'_>, CoreError> {
        match self {
            Gain::Scalar(g) => {
                if !g.is_finite() {
                    return Err(CoreError::NonFiniteGain {
                        gain: name,
                        value: *g,
                    });
                }
                if r != m && *g != 0.0 {
                    return Err(CoreError::ScalarGainNonSquare {
                        gain: name,
                        inputs: r,
                        outputs: m,
                    });
                }
                Ok(GainView::Scalar(*g))
            }
            Gain::Matrix(k) => {
                if k.nrows() != r || k.ncols() != m {
                    return Err(CoreError::GainShape {
                        gain: name,
                        rows: k.nrows(),
                        cols: k.ncols(),
                        expected_rows: r,
                        expected_cols: m,
                    });
                }
                for j in 0..m {
                    for i in 0..r {
                        if !k[(i, j)].is_finite() {
                            return Err(CoreError::NonFiniteGain {
                                gain: name,
                                value: k[(i, j)],
                            });
                        }
                    }
                }
                Ok(GainView::Matrix(k))
            }
        }
    }
}

/// The four named gains of the fast law (eq. 3); other laws use a subset (see [`Law::normalise`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Gains {
    /// Proportional gain on e_k.
    pub lp1: Gain,
    /// Gain on the trial difference e_{k-1} - e_k (PD-type: the derivative gain Ld).
    pub ld1: Gain,
    /// Proportional current-trial feedback gain on e_{k+1}.
    pub lp2: Gain,
    /// Gain on the difference e_k - e_{k+1}.
    pub ld2: Gain,
}

impl Gains {
    /// All four gains as scalars.
    pub fn scalars(lp1: f64, ld1: f64, lp2: f64, ld2: f64) -> Self {
        Self {
            lp1: Gain::Scalar(lp1),
            ld1: Gain::Scalar(ld1),
            lp2: Gain::Scalar(lp2),
            ld2: Gain::Scalar(ld2),
        }
    }
}

/// A law in normalised form: the coefficient matrices (each r x m) the kernels apply.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalisedLaw {
    /// The named law this came from.
    pub law: Law,
    /// Coefficient on S e_{k-1}.
    pub ld1: Mat<f64>,
    /// Coefficient on S e_k (re-derived: K1 = Lp1 - Ld1 + Ld2 for the fast law).
    pub k1: Mat<f64>,
    /// Coefficient on S Δ e_k (PD-type only).
    pub kd: Option<Mat<f64>>,
    /// Current-trial feedback coefficient on e_{k+1} (K2 = Lp2 - Ld2), never shifted.
    pub k2: Mat<f64>,
    /// K1 as the publication prints it (Lp1 + Ld1 + Ld2), used only for `rho_bar_paper`.
    pub k1_paper: Mat<f64>,
    /// Lp1, for the P-type and lambda-norm conditions.
    pub lp1: Mat<f64>,
}

/// What e_0 (the error "before" trial 1) is taken to be in the first update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum E0Convention {
    /// e_0 := e_1: no previous difference yet, so Ld1 (e_0 - e_1) = 0 (the default).
    #[default]
    RepeatFirst,
    /// e_0 := 0.
    Zero,
}
