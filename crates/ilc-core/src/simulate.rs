//! An independent second simulator: plain time-domain state-space recursion.
//!
//! It never touches Markov parameters or lifted matrices: every trial runs the closed
//! loop x(i+1) = A x(i) + B u(i), y(i) = C x(i) + D u(i), u(i) = l(i) + K2 e(i), solving
//! the algebraic loop (I + D K2) e(i) = yd(i) - C x(i) - D l(i) at every sample, and it
//! applies the learning law in its *named* (un-normalised) form. The lifted kernels are
//! tested against it.

use crate::error::CoreError;
use crate::law::{E0Convention, Gains, Law};
use crate::plant::DiscretePlant;
use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef};

/// One simulated trial.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedTrial {
    /// Error e = yd - y (N x m).
    pub e: Mat<f64>,
    /// Input u (N x r).
    pub u: Mat<f64>,
}

/// What to simulate.
#[derive(Debug, Clone, Copy)]
pub struct Simulation<'a> {
    /// The plant.
    pub plant: &'a DiscretePlant,
    /// The named law.
    pub law: Law,
    /// Named gains (as given to [`Law::normalise`]).
    pub gains: &'a Gains,
    /// Lead of the learning terms.
    pub lead: usize,
    /// Reference yd (N x m).
    pub reference: MatRef<'a, f64>,
    /// Initial input (N x r), `None`: zero.
    pub initial_input: Option<MatRef<'a, f64>>,
    /// Initial state of every trial, `None`: zero.
    pub x0: Option<&'a [f64]>,
    /// Number of trials (trial 1 = initial input, open loop).
    pub trials: usize,
    /// e_0 convention.
    pub e0: E0Convention,
}

/// Runs the trials by time-domain recursion; returns one record per trial.
pub fn simulate_time_domain(sim: &Simulation<'_>) -> Result<Vec<SimulatedTrial>, CoreError> {
    let p = sim.plant;
    let (n, m, r, nx) = (
        sim.reference.nrows(),
        p.n_outputs(),
        p.n_inputs(),
        p.n_states(),
    );
    let g = |gain: &crate::law::Gain, name| gain.to_matrix(name, m, r);
    let lp1 = g(&sim.gains.lp1, "Lp1")?;
    let ld1 = g(&sim.gains.ld1, "Ld1")?;
    let lp2 = g(&sim.gains.lp2, "Lp2")?;
    let ld2 = g(&sim.gains.ld2, "Ld2")?;
    let zero = Mat::<f64>::zeros(r, m);
    // Feedback gain on the current trial's error, per law.
    let kfb: Mat<f64> = match sim.law {
        Law::Fast => Mat::from_fn(r, m, |i, j| lp2[(i, j)] - ld2[(i, j)]),
        _ => zero.clone(),
    };
    let lam = sim.lead;
    let dt = p.dt();
    // e(j) of a stored trial, zero past the horizon and before the start.
    let at = |e: &Mat<f64>, j: isize, a: usize| -> f64 {
        if j < 0 || j as usize >= n {
            0.0
        } else {
            e[(j as usize, a)]
        }
    };
    let loop_matrix = Mat::from_fn(m, m, |i, j| {
        let mut s = if i == j { 1.0 } else { 0.0 };
        for k in 0..r {
            s += p.d()[(i, k)] * kfb[(k, j)];
        }
        s
    });
    let lu = loop_matrix.partial_piv_lu();
    let mut out: Vec<SimulatedTrial> = Vec::with_capacity(sim.trials);
    for trial in 1..=sim.trials {
        let mut x: Vec<f64> = (0..nx).map(|k| sim.x0.map_or(0.0, |x0| x0[k])).collect();
        let mut e = Mat::<f64>::zeros(n, m);
        let mut u = Mat::<f64>::zeros(n, r);
        for i in 0..n {
            // Learning part l(i) (the input before current-trial feedback).
            let mut l = vec![0.0; r];
            let fb_active = trial >= 2;
            if trial == 1 {
                for (k, lk) in l.iter_mut().enumerate() {
                    *lk = sim.initial_input.map_or(0.0, |u1| u1[(i, k)]);
                }
            } else {
                let prev = &out[trial - 2];
                // Trial k-1; for the first update (trial 2) e_0 is e_1 or zero by convention.
                let prev2 = if trial >= 3 { &out[trial - 3] } else { &out[0] };
                let e0_zero = trial == 2 && sim.e0 == E0Convention::Zero;
                let j = (i + lam) as isize;
                for (k, lk) in l.iter_mut().enumerate() {
                    let mut s = prev.u[(i, k)];
                    for a in 0..m {
                        let ek = at(&prev.e, j, a);
                        let ekm1 = if e0_zero { 0.0 } else { at(&prev2.e, j, a) };
                        s += match sim.law {
                            Law::Fast => {
                                lp1[(k, a)] * ek + ld1[(k, a)] * (ekm1 - ek) + ld2[(k, a)] * ek
                            }
                            Law::OpenLoopDifference => lp1[(k, a)] * ek + ld1[(k, a)] * (ekm1 - ek),
                            Law::PType => lp1[(k, a)] * ek,
                            Law::PdType => {
                                // Backward difference of the shifted error; zero past the horizon.
                                let de = if (j as usize) < n {
                                    (ek - at(&prev.e, j - 1, a)) / dt
                                } else {
                                    0.0
                                };
                                lp1[(k, a)] * ek + ld1[(k, a)] * de
                            }
                        };
                    }
                    *lk = s;
                }
            }
            // Algebraic loop: (I + D Kfb) e(i) = yd(i) - C x - D l.
            let rhs = Mat::from_fn(m, 1, |a, _| {
                let mut v = sim.reference[(i, a)];
                for (k, xk) in x.iter().enumerate() {
                    v -= p.c()[(a, k)] * xk;
                }
                for (k, lk) in l.iter().enumerate() {
                    v -= p.d()[(a, k)] * lk;
                }
                v
            });
            let ei = if fb_active { lu.solve(&rhs) } else { rhs };
            for a in 0..m {
                e[(i, a)] = ei[(a, 0)];
            }
            for k in 0..r {
                let mut uk = l[k];
                if fb_active {
                    for a in 0..m {
                        uk += kfb[(k, a)] * ei[(a, 0)];
                    }
                }
                u[(i, k)] = uk;
            }
            let mut xn = vec![0.0; nx];
            for (a, xa) in xn.iter_mut().enumerate() {
                let mut s = 0.0;
                for (k, xk) in x.iter().enumerate() {
                    s += p.a()[(a, k)] * xk;
                }
                for k in 0..r {
                    s += p.b()[(a, k)] * u[(i, k)];
                }
                *xa = s;
            }
            x = xn;
        }
        out.push(SimulatedTrial { e, u });
    }
    Ok(out)
}
