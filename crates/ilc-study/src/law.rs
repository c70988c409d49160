//! Learning laws and their gain grids: each gain an axis (or zipped with others into one),
//! combined as a cartesian product, optionally filtered by constraints.

use std::fmt;

use crate::constraint::Constraint;
use crate::grid::Grid;

/// The learning laws of ilc-math.md section 3.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LawKind {
    /// The fast law (eq. 3): gains lp1, ld1, lp2, ld2.
    Fast,
    /// Open-loop difference law (eq. 4): lp1, ld1 (the fast law with lp2 = ld2 = 0).
    OpenLoopDifference,
    /// Classical P-type law (eq. 5): lp1.
    PType,
    /// PD-type law u_{k+1} = u_k + Lp e_k + Ld (d/dt) e_k: lp, ld.
    PdType,
}

impl LawKind {
    /// The name used in study files and result tables.
    pub fn name(self) -> &'static str {
        match self {
            LawKind::Fast => "fast",
            LawKind::OpenLoopDifference => "open-loop-difference",
            LawKind::PType => "p-type",
            LawKind::PdType => "pd-type",
        }
    }

    /// The gains this law takes, in canonical order.
    pub fn gains(self) -> &'static [GainName] {
        use GainName::*;
        match self {
            LawKind::Fast => &[Lp1, Ld1, Lp2, Ld2],
            LawKind::OpenLoopDifference => &[Lp1, Ld1],
            LawKind::PType => &[Lp1],
            LawKind::PdType => &[Lp, Ld],
        }
    }
}

impl fmt::Display for LawKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A gain's name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum GainName {
    /// Lp1: on e_k.
    Lp1,
    /// Ld1: on (e_{k-1} - e_k).
    Ld1,
    /// Lp2: on e_{k+1} (current-trial feedback).
    Lp2,
    /// Ld2: on (e_k - e_{k+1}).
    Ld2,
    /// Lp of the PD-type law.
    Lp,
    /// Ld of the PD-type law.
    Ld,
}

impl GainName {
    /// All gain names in canonical order.
    pub const ALL: [GainName; 6] = [
        GainName::Lp1,
        GainName::Ld1,
        GainName::Lp2,
        GainName::Ld2,
        GainName::Lp,
        GainName::Ld,
    ];

    /// The key used in study files (`lp1`, ...).
    pub fn name(self) -> &'static str {
        match self {
            GainName::Lp1 => "lp1",
            GainName::Ld1 => "ld1",
            GainName::Lp2 => "lp2",
            GainName::Ld2 => "ld2",
            GainName::Lp => "lp",
            GainName::Ld => "ld",
        }
    }

    /// Parses a file key.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|g| g.name() == s)
    }
}

/// The gains of one job; `None` for gains the law does not take. Scalar gains mean that
/// multiple of the identity (the plant must have as many inputs as outputs).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Gains {
    /// Lp1.
    pub lp1: Option<f64>,
    /// Ld1.
    pub ld1: Option<f64>,
    /// Lp2.
    pub lp2: Option<f64>,
    /// Ld2.
    pub ld2: Option<f64>,
    /// Lp (PD-type).
    pub lp: Option<f64>,
    /// Ld (PD-type).
    pub ld: Option<f64>,
}

impl Gains {
    /// The value of one gain.
    pub fn get(&self, g: GainName) -> Option<f64> {
        match g {
            GainName::Lp1 => self.lp1,
            GainName::Ld1 => self.ld1,
            GainName::Lp2 => self.lp2,
            GainName::Ld2 => self.ld2,
            GainName::Lp => self.lp,
            GainName::Ld => self.ld,
        }
    }

    /// Sets one gain.
    pub fn set(&mut self, g: GainName, v: f64) {
        let slot = match g {
            GainName::Lp1 => &mut self.lp1,
            GainName::Ld1 => &mut self.ld1,
            GainName::Lp2 => &mut self.lp2,
            GainName::Ld2 => &mut self.ld2,
            GainName::Lp => &mut self.lp,
            GainName::Ld => &mut self.ld,
        };
        *slot = Some(v);
    }

    /// K1 = Lp1 - Ld1 + Ld2 (the coefficient on e_k of the collected fast law; absent gains
    /// count as 0).
    pub fn k1(&self) -> f64 {
        self.lp1.unwrap_or(0.0) - self.ld1.unwrap_or(0.0) + self.ld2.unwrap_or(0.0)
    }

    /// K2 = Lp2 - Ld2 (the current-trial feedback gain; 0 for laws without it).
    pub fn k2(&self) -> f64 {
        crate::grid::normalise_zero(self.lp2.unwrap_or(0.0) - self.ld2.unwrap_or(0.0))
    }
}

/// One axis of a law's gain grid: a single gain, or a zipped group stepping together.
#[derive(Clone, Debug, PartialEq)]
pub struct GainAxis {
    /// The gains of this axis (one, or several zipped).
    pub gains: Vec<GainName>,
    /// Their grids, all of the same length.
    pub grids: Vec<Grid>,
}

impl GainAxis {
    /// Number of points on this axis.
    pub fn len(&self) -> u64 {
        self.grids.first().map_or(0, Grid::len)
    }
    /// True when the axis has no points (never after validation).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A `[[laws]]` entry, resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct LawSpec {
    /// The law.
    pub kind: LawKind,
    /// Label for result tables (default: the law's name); not part of job keys.
    pub label: String,
    /// Gain axes: zipped groups in file order, then single gains in canonical order.
    pub axes: Vec<GainAxis>,
    /// Constraints; a point is kept when all hold.
    pub constraints: Vec<Constraint>,
}

/// Names a constraint may use, in the order of [`LawSpec::constraint_values`].
pub const CONSTRAINT_VARS: [&str; 8] = ["lp1", "ld1", "lp2", "ld2", "lp", "ld", "k1", "k2"];

impl LawSpec {
    /// Points of the unfiltered grid (product of the axes), `None` on overflow.
    pub fn grid_len(&self) -> Option<u64> {
        self.axes
            .iter()
            .try_fold(1u64, |acc, a| acc.checked_mul(a.len()))
    }

    /// The gains at point `i` of the unfiltered grid (last axis fastest).
    pub fn point(&self, i: u64) -> Gains {
        let mut g = Gains::default();
        let mut rem = i;
        for axis in self.axes.iter().rev() {
            let n = axis.len().max(1);
            let j = rem % n;
            rem /= n;
            for (name, grid) in axis.gains.iter().zip(&axis.grids) {
                g.set(*name, grid.get(j));
            }
        }
        g
    }

    /// Variable values for constraints, in the order of [`CONSTRAINT_VARS`].
    pub fn constraint_values(g: &Gains) -> [f64; 8] {
        let f = |v: Option<f64>| v.unwrap_or(f64::NAN);
        [
            f(g.lp1),
            f(g.ld1),
            f(g.lp2),
            f(g.ld2),
            f(g.lp),
            f(g.ld),
            g.k1(),
            g.k2(),
        ]
    }

    /// Whether a point passes every constraint.
    pub fn accepts(&self, g: &Gains) -> bool {
        if self.constraints.is_empty() {
            return true;
        }
        let v = Self::constraint_values(g);
        self.constraints.iter().all(|c| c.holds(&v))
    }

    /// Points that pass the constraints. O(number of axes) without constraints; with
    /// constraints it evaluates every point of this law's gain grid once.
    pub fn count(&self) -> Option<u64> {
        let n = self.grid_len()?;
        if self.constraints.is_empty() {
            return Some(n);
        }
        Some((0..n).filter(|&i| self.accepts(&self.point(i))).count() as u64)
    }
}
