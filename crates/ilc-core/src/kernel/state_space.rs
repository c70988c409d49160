//! The state-space recursion kernel: the closed loop with current-trial feedback is itself
//! a state-space system, so a trial is one pass over the N samples, O(N n (n + r + m)) work
//! and O(n) state per job, with no lifted matrix at all.
//!
//! With the free response folded into the reference term r (the runner passes
//! r = yd - O x0 - v), every trial starts from x = 0 and, per sample i,
//!
//! ```text
//! (I + D K2) e(i) = r(i) - C x(i) - D w(i),   u(i) = w(i) + K2 e(i),   x(i+1) = Ad x(i) + Bd u(i)
//! ```
//!
//! which is e = S r - T w exactly (forward substitution of the lifted system, sample by sample).
//! Jobs advance [`LANES`] at a time in lane arrays (structure of arrays over jobs); the lane loops
//! are plain loops the compiler vectorises. Lanes never interact and the last group is padded
//! with zero lanes, so a job's arithmetic is the same whatever its neighbours.

use super::TrialKernel;
use crate::operator::Operator;
use faer::{MatMut, MatRef, Par};

pub(super) const NAME: &str = "state-space";

/// Jobs advanced together in one lane group.
pub const LANES: usize = 8;

type Lane = [f64; LANES];

/// What one recursion pass computes.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// e = r - G u (no feedback): `w` is u.
    Open,
    /// e = S r - T w (feedback through K2).
    Closed,
}

/// The state-space lane kernel (see the module docs). Holds the plant's matrices flattened
/// row-major and lane workspaces; allocation-free after construction.
#[derive(Debug, Clone)]
pub struct StateSpaceLanes {
    n: usize,
    m: usize,
    r: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
    k2: Vec<f64>,
    m0_inv: Vec<f64>,
    x: Vec<Lane>,
    x_next: Vec<Lane>,
    w: Vec<Lane>,
    v: Vec<Lane>,
    e: Vec<Lane>,
    u: Vec<Lane>,
}

fn flat(m: MatRef<'_, f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)]))
        .collect()
}

impl StateSpaceLanes {
    /// A kernel for `op`'s plant and K2 (reads only the plant, K2 and (I + D K2)^-1: no lifted matrix).
    pub fn new(op: &Operator) -> Self {
        let p = op.plant();
        let (n, m, r) = (p.n_states(), p.n_outputs(), p.n_inputs());
        Self {
            n,
            m,
            r,
            a: flat(p.a()),
            b: flat(p.b()),
            c: flat(p.c()),
            d: flat(p.d()),
            k2: flat(op.k2()),
            m0_inv: flat(op.feedthrough_inv()),
            x: vec![[0.0; LANES]; n],
            x_next: vec![[0.0; LANES]; n],
            w: vec![[0.0; LANES]; r],
            v: vec![[0.0; LANES]; m],
            e: vec![[0.0; LANES]; m],
            u: vec![[0.0; LANES]; r],
        }
    }

    /// One pass over the samples for every column: `e = sign * (S r - T w)`-style recursion.
    /// `w` (N r x J) may be absent (zero), `r` (N m x J) may be absent (zero); `base` is added
    /// to the result when given.
    fn run(
        &mut self,
        mode: Mode,
        w: Option<MatRef<'_, f64>>,
        r: Option<MatRef<'_, f64>>,
        base: Option<MatRef<'_, f64>>,
        mut out: MatMut<'_, f64>,
    ) {
        let (n, m, ni) = (self.n, self.m, self.r);
        let j = out.ncols();
        let n_samples = out.nrows() / m;
        let mut c0 = 0;
        while c0 < j {
            let width = LANES.min(j - c0);
            for x in self.x.iter_mut() {
                *x = [0.0; LANES];
            }
            for i in 0..n_samples {
                // Inputs of this sample (zero in padded lanes).
                for k in 0..ni {
                    let wk = &mut self.w[k];
                    *wk = [0.0; LANES];
                    if let Some(w) = w {
                        for (l, v) in wk.iter_mut().enumerate().take(width) {
                            *v = w[(i * ni + k, c0 + l)];
                        }
                    }
                }
                // v = r - C x - D w.
                for a in 0..m {
                    let mut acc = [0.0; LANES];
                    if let Some(r) = r {
                        for (l, v) in acc.iter_mut().enumerate().take(width) {
                            *v = r[(i * m + a, c0 + l)];
                        }
                    }
                    for (s, x) in self.x.iter().enumerate() {
                        let cs = self.c[a * n + s];
                        for l in 0..LANES {
                            acc[l] -= cs * x[l];
                        }
                    }
                    for (k, wk) in self.w.iter().enumerate() {
                        let dk = self.d[a * ni + k];
                        for l in 0..LANES {
                            acc[l] -= dk * wk[l];
                        }
                    }
                    self.v[a] = acc;
                }
                match mode {
                    Mode::Open => {
                        self.e.copy_from_slice(&self.v);
                        self.u.copy_from_slice(&self.w);
                    }
                    Mode::Closed => {
                        // e = (I + D K2)^-1 v, u = w + K2 e.
                        for a in 0..m {
                            let mut acc = [0.0; LANES];
                            for (b, vb) in self.v.iter().enumerate() {
                                let g = self.m0_inv[a * m + b];
                                for l in 0..LANES {
                                    acc[l] += g * vb[l];
                                }
                            }
                            self.e[a] = acc;
                        }
                        for k in 0..ni {
                            let mut acc = self.w[k];
                            for (a, ea) in self.e.iter().enumerate() {
                                let g = self.k2[k * m + a];
                                for l in 0..LANES {
                                    acc[l] += g * ea[l];
                                }
                            }
                            self.u[k] = acc;
                        }
                    }
                }
                for a in 0..m {
                    let ea = &self.e[a];
                    for l in 0..width {
                        let row = i * m + a;
                        out[(row, c0 + l)] = match base {
                            Some(b) => b[(row, c0 + l)] + ea[l],
                            None => ea[l],
                        };
                    }
                }
                // x <- A x + B u.
                for s in 0..n {
                    let mut acc = [0.0; LANES];
                    for (t, xt) in self.x.iter().enumerate() {
                        let g = self.a[s * n + t];
                        for l in 0..LANES {
                            acc[l] += g * xt[l];
                        }
                    }
                    for (k, uk) in self.u.iter().enumerate() {
                        let g = self.b[s * ni + k];
                        for l in 0..LANES {
                            acc[l] += g * uk[l];
                        }
                    }
                    self.x_next[s] = acc;
                }
                std::mem::swap(&mut self.x, &mut self.x_next);
            }
            c0 += width;
        }
    }
}

impl TrialKernel for StateSpaceLanes {
    fn name(&self) -> &'static str {
        NAME
    }

    fn open_loop(
        &mut self,
        _op: &Operator,
        u: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.run(Mode::Open, Some(u), Some(r), None, e);
    }

    fn apply_s(&mut self, _op: &Operator, r: MatRef<'_, f64>, out: MatMut<'_, f64>, _par: Par) {
        self.run(Mode::Closed, None, Some(r), None, out);
    }

    fn closed_loop(
        &mut self,
        _op: &Operator,
        w: MatRef<'_, f64>,
        sr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        self.run(Mode::Closed, Some(w), None, Some(sr), e);
    }

    fn closed_loop_stacked(
        &mut self,
        op: &Operator,
        wr: MatRef<'_, f64>,
        e: MatMut<'_, f64>,
        _par: Par,
    ) {
        let nr = op.n_samples() * op.n_inputs();
        let (w, r) = wr.split_at_row(nr);
        self.run(Mode::Closed, Some(w), Some(r), None, e);
    }
}
