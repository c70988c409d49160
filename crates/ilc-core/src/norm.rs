//! Signal norms with the max over components inside (ilc-math.md §4).
//!
//! For a sampled signal f(t_i) in R^m, i = 0..N-1, t_i = i dt, with
//! a_i = max_j |f_j(t_i)|:
//!
//! - `Lp(p)`, 1 <= p < inf: (sum_i a_i^p dt)^(1/p) (left Riemann sum over all N samples);
//!   `Lp(inf)` is the sup norm.
//! - `Sup`: max_i a_i.
//! - `Lambda(l)`, l > 0: max_i exp(-l t_i) a_i.
//!
//! Lifted signals are sample-major slices of length N m.

use crate::error::CoreError;

/// A signal norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Norm {
    /// Lebesgue-p norm, p in [1, inf] (p = inf is the sup norm).
    Lp(f64),
    /// Sup norm.
    Sup,
    /// Lambda norm with weight exp(-lambda t), lambda > 0.
    Lambda(f64),
}

impl Norm {
    /// Checks p in [1, inf] and lambda > 0 finite.
    pub fn validate(&self) -> Result<(), CoreError> {
        match *self {
            Norm::Lp(p) if p.is_nan() || p < 1.0 => Err(CoreError::InvalidNorm {
                what: "p",
                value: p,
                why: "p must lie in [1, inf]",
            }),
            Norm::Lambda(l) if !(l.is_finite() && l > 0.0) => Err(CoreError::InvalidNorm {
                what: "lambda",
                value: l,
                why: "lambda must be finite and > 0",
            }),
            _ => Ok(()),
        }
    }

    /// True for the norms the convergence theorem speaks about (Lp and sup, not lambda).
    pub fn is_lebesgue(&self) -> bool {
        !matches!(self, Norm::Lambda(_))
    }

    /// The norm of a sample-major signal of `m` channels sampled with step `dt`.
    ///
    /// Non-finite samples give a non-finite result (NaN propagates as NaN, inf as inf).
    pub fn eval(&self, f: &[f64], m: usize, dt: f64) -> f64 {
        self.eval_iter(f.chunks_exact(m).map(sample_max), dt)
    }

    /// The norm from the per-sample maxima a_i = max_j |f_j(t_i)| (see [`sample_maxima`]):
    /// lets several norms share one pass over a signal.
    pub fn eval_maxima(&self, a: &[f64], dt: f64) -> f64 {
        match *self {
            Norm::Sup => max_slice(a),
            Norm::Lp(p) if p.is_infinite() => max_slice(a),
            // L1 and L2 (the common curves): the direct sums vectorised; the rare cases (NaN,
            // overflow, underflow, all zero) go the general way, which repeats the same sums.
            Norm::Lp(p) if p == 1.0 || p == 2.0 => {
                let direct = if p == 1.0 {
                    sum4_slice(a, |x| x)
                } else {
                    sum4_slice(a, |x| x * x)
                };
                if direct.is_finite() && direct > LP_DIRECT_FLOOR {
                    lp_root(direct, dt, p)
                } else {
                    self.eval_iter(a.iter().copied(), dt)
                }
            }
            _ => self.eval_iter(a.iter().copied(), dt),
        }
    }

    fn eval_iter<I: Iterator<Item = f64> + Clone>(&self, a: I, dt: f64) -> f64 {
        match *self {
            Norm::Sup => max_of(a),
            Norm::Lp(p) if p.is_infinite() => max_of(a),
            Norm::Lp(p) => lp_of(a, dt, p),
            Norm::Lambda(l) => {
                let decay = (-l * dt).exp();
                let mut w = 1.0;
                let mut best = 0.0_f64;
                let mut nan = false;
                for (i, x) in a.enumerate() {
                    // exp(-l t_i) recomputed exactly every 64 samples to bound drift.
                    if i % 64 == 0 {
                        w = (-l * dt * i as f64).exp();
                    }
                    let v = w * x;
                    best = if v > best { v } else { best };
                    nan |= v.is_nan();
                    w *= decay;
                }
                if nan {
                    f64::NAN
                } else {
                    best
                }
            }
        }
    }
}

/// Writes a_i = max_j |f_j(t_i)| for every sample of a sample-major signal into `out`
/// (length N); NaN where a component is NaN.
pub fn sample_maxima(f: &[f64], m: usize, out: &mut [f64]) {
    if m == 1 {
        for (o, v) in out.iter_mut().zip(f) {
            *o = v.abs();
        }
    } else {
        for (o, row) in out.iter_mut().zip(f.chunks_exact(m)) {
            *o = sample_max(row);
        }
    }
}

fn max_of<I: Iterator<Item = f64>>(a: I) -> f64 {
    // Select-based max (compiles to a vector max) with a separate NaN flag.
    let mut best = 0.0_f64;
    let mut nan = false;
    for x in a {
        best = if x > best { x } else { best };
        nan |= x.is_nan();
    }
    if nan {
        f64::NAN
    } else {
        best
    }
}

/// [`max_of`] over a slice with eight independent running maxima, so the compiler can use
/// vector max instructions without a serial dependency. The maximum does not depend on the
/// order, so the result is the same bits as [`max_of`]'s.
fn max_slice(a: &[f64]) -> f64 {
    const K: usize = 8;
    let mut best = [0.0_f64; K];
    let mut nan = [false; K];
    let chunks = a.chunks_exact(K);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..K {
            let x = c[k];
            best[k] = if x > best[k] { x } else { best[k] };
            nan[k] |= x.is_nan();
        }
    }
    for (k, &x) in rest.iter().enumerate() {
        best[k] = if x > best[k] { x } else { best[k] };
        nan[k] |= x.is_nan();
    }
    if nan.iter().any(|&v| v) {
        f64::NAN
    } else {
        max_of(best.into_iter())
    }
}

/// [`sum4`] of `f` over a slice, four lanes at a time: element i goes to accumulator i mod 4 in
/// increasing i, exactly as in [`sum4`], so the bits are the same; the compiler vectorises it.
#[inline]
fn sum4_slice(a: &[f64], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0_f64; 4];
    let chunks = a.chunks_exact(4);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..4 {
            acc[k] += f(c[k]);
        }
    }
    for (k, &x) in rest.iter().enumerate() {
        acc[k] += f(x);
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

/// Sum with four accumulators (breaks the floating-point add latency chain).
fn sum4<I: Iterator<Item = f64>>(a: I) -> f64 {
    let mut acc = [0.0_f64; 4];
    for (i, x) in a.enumerate() {
        acc[i & 3] += x;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

/// x^p for x >= 0: integer p by repeated multiplication, half-integer p with one sqrt,
/// otherwise `powf`.
#[inline]
fn pow_p(x: f64, p: f64, ip: Option<i32>, half: bool) -> f64 {
    match ip {
        Some(k) if half => x.powi(k) * x.sqrt(),
        Some(k) => x.powi(k),
        None => x.powf(p),
    }
}

/// Below this a direct sum of a_i^p may have lost digits to underflow: rescale by the maximum.
pub(crate) const LP_DIRECT_FLOOR: f64 = 1e-280;

/// (direct dt)^(1/p) for a direct sum `direct` of a_i^p (sqrt for p = 2, no root for p = 1).
#[inline]
pub(crate) fn lp_root(direct: f64, dt: f64, p: f64) -> f64 {
    if p == 1.0 {
        direct * dt
    } else if p == 2.0 {
        (direct * dt).sqrt()
    } else {
        (direct * dt).powf(1.0 / p)
    }
}

/// (sum a_i^p dt)^(1/p): summed directly, and again scaled by M = max a_i only when the
/// direct sum overflows or underflows.
fn lp_of<I: Iterator<Item = f64> + Clone>(a: I, dt: f64, p: f64) -> f64 {
    let twice = 2.0 * p;
    let (ip, half) = if p.fract() == 0.0 && p <= 64.0 {
        (Some(p as i32), false)
    } else if twice.fract() == 0.0 && p <= 64.0 {
        (Some(p.floor() as i32), true)
    } else {
        (None, false)
    };
    let direct: f64 = if p == 1.0 {
        sum4(a.clone())
    } else if p == 2.0 {
        sum4(a.clone().map(|x| x * x))
    } else {
        sum4(a.clone().map(|x| pow_p(x, p, ip, half)))
    };
    if direct.is_nan() {
        return direct;
    }
    if direct.is_finite() && (direct > LP_DIRECT_FLOOR || direct == 0.0 && max_of(a.clone()) == 0.0)
    {
        return lp_root(direct, dt, p);
    }
    let big = max_of(a.clone());
    if !big.is_finite() || big == 0.0 {
        return big;
    }
    let s = sum4(a.map(|x| pow_p(x / big, p, ip, half)));
    // The root as the direct sums take it (sqrt for p = 2): `powf(y, 0.5)` was rewritten to sqrt
    // or not depending on whether the compiler saw p, so the same sums could differ by an ulp
    // between two callers.
    big * lp_root(s, dt, p)
}

/// max_j |f_j(t_i)| at sample i; NaN when any component is NaN.
#[inline]
fn sample_max(row: &[f64]) -> f64 {
    let mut a = 0.0_f64;
    for &v in row {
        let x = v.abs();
        if x > a || x.is_nan() {
            a = x;
            if a.is_nan() {
                return a;
            }
        }
    }
    a
}

/// Sup norm max_i max_j |f_j(t_i)|.
pub fn sup_norm(f: &[f64], m: usize) -> f64 {
    max_of(f.chunks_exact(m).map(sample_max))
}

/// Lp norm (sum_i a_i^p dt)^(1/p) with a_i = max_j |f_j(t_i)|, robust to overflow for large p.
pub fn lp_norm(f: &[f64], m: usize, dt: f64, p: f64) -> f64 {
    Norm::Lp(p).eval(f, m, dt)
}

/// Lambda norm max_i exp(-lambda t_i) max_j |f_j(t_i)|, t_i = i dt.
pub fn lambda_norm(f: &[f64], m: usize, dt: f64, lambda: f64) -> f64 {
    Norm::Lambda(lambda).eval(f, m, dt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sup_of_no_samples_is_positive_zero() {
        // The runner's bookkeeping takes +0 for the sup over no uncontrollable samples (lead 0)
        // without calling eval_maxima; this is what eval_maxima gives.
        for norm in [Norm::Sup, Norm::Lp(f64::INFINITY)] {
            for dt in [1e-3, 0.01, 1.0] {
                assert_eq!(norm.eval_maxima(&[], dt).to_bits(), 0.0_f64.to_bits());
            }
        }
    }

    /// The eight-way slice maximum is bit for bit the serial one, NaN included, for every length.
    #[test]
    fn max_slice_equals_the_serial_maximum() {
        let mut state = 0x2545_F491_4F6C_DD1D_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for len in 0..70 {
            for case in 0..20 {
                let mut a: Vec<f64> = (0..len).map(|_| next() * 10.0).collect();
                if case % 5 == 1 && len > 0 {
                    let at = (next() * len as f64) as usize % len;
                    a[at] = f64::NAN;
                }
                if case % 5 == 2 && len > 0 {
                    a[len - 1] = f64::INFINITY;
                }
                let (fast, serial) = (max_slice(&a), max_of(a.iter().copied()));
                assert_eq!(
                    fast.to_bits(),
                    serial.to_bits(),
                    "len {len}, case {case}: {a:?}"
                );
                // The slice paths of L1, L2 and sup equal the general iterator path, bit for bit
                // (also on tiny values that take the rescaled way).
                for scale in [1.0, 1e-200] {
                    let b: Vec<f64> = a.iter().map(|x| x * scale).collect();
                    for norm in [Norm::Lp(1.0), Norm::Lp(2.0), Norm::Sup] {
                        let fast = norm.eval_maxima(&b, 0.01);
                        let general = norm.eval_iter(b.iter().copied(), 0.01);
                        assert_eq!(fast.to_bits(), general.to_bits(), "{norm:?} len {len}");
                    }
                }
            }
        }
    }
}
