//! The fixed-order dot product the O(N^2) sums of the lifted representation share (the block
//! forward substitution for T and S, the FFT kernel's direct lags): fast, because the compiler
//! runs in AVX2 registers where the CPU has them, and the same bits on every machine and
//! instruction set, because its order is fixed and nothing is fused.

/// Partial sums of [`dot`]: element i goes to partial sum i mod LANES (two AVX2 vectors; on
/// AVX-512 machines those are as fast as one wider vector here, which would also need Rust 1.89
/// intrinsics above the workspace's minimum version).
/// More partial sums (32 were tried) were no faster: the long sums of the T and S blocks
/// stream their operands from the L2 cache.
const LANES: usize = 8;

/// The dot product of two equally long slices in a fixed order ([`LANES`] partial sums over
/// chunks of [`LANES`], combined pairwise, then the remainder in order; every product and sum
/// rounded on its own): the same bits on every machine, in AVX2 registers where the CPU has
/// them (else the portable loop).
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_fixed(a, b)
}

/// [`dot_fixed`]'s order in AVX2 registers: lane k of vector v is partial sum 4 v + k.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_avx2(a: &[f64], b: &[f64]) -> f64 {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_setzero_pd, _mm256_storeu_pd,
    };
    let len = a.len().min(b.len());
    let full = len / LANES * LANES;
    let mut acc = [_mm256_setzero_pd(); LANES / 4];
    let mut i = 0;
    while i < full {
        for (v, acc) in acc.iter_mut().enumerate() {
            // SAFETY: i + 4 v + 4 <= full <= len of both slices.
            let (x, y) = unsafe {
                (
                    _mm256_loadu_pd(a.as_ptr().add(i + 4 * v)),
                    _mm256_loadu_pd(b.as_ptr().add(i + 4 * v)),
                )
            };
            *acc = _mm256_add_pd(*acc, _mm256_mul_pd(x, y));
        }
        i += LANES;
    }
    let mut part = [0.0_f64; LANES];
    for (v, acc) in acc.iter().enumerate() {
        // SAFETY: `part` holds LANES = 4 (LANES / 4) f64.
        unsafe { _mm256_storeu_pd(part.as_mut_ptr().add(4 * v), *acc) };
    }
    finish(part, &a[full..len], &b[full..len])
}

/// The partial sums combined pairwise (neighbours first, as a balanced tree), then the
/// remainder added in order.
#[inline(always)]
fn finish(mut part: [f64; LANES], ra: &[f64], rb: &[f64]) -> f64 {
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for k in 0..width {
            part[k] = part[2 * k] + part[2 * k + 1];
        }
    }
    let mut sum = part[0];
    for (x, y) in ra.iter().zip(rb) {
        sum += x * y;
    }
    sum
}

/// The one definition of [`dot`]'s order, portable.
#[inline(always)]
fn dot_fixed(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let full = len / LANES * LANES;
    let mut part = [0.0_f64; LANES];
    for (x, y) in a[..full]
        .chunks_exact(LANES)
        .zip(b[..full].chunks_exact(LANES))
    {
        for k in 0..LANES {
            part[k] += x[k] * y[k];
        }
    }
    finish(part, &a[full..], &b[full..])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every instruction-set path gives the bits of the portable order, for every remainder
    /// length, and the order is the documented one (checked against a direct evaluation of it).
    #[test]
    fn every_path_gives_the_bits_of_the_fixed_order() {
        let v = |k: usize| ((k as f64 * 0.7311).sin() * 1e3).exp2().fract() - 0.5;
        for len in 0..100 {
            let a: Vec<f64> = (0..len).map(|k| v(k) * 1e-3).collect();
            let b: Vec<f64> = (0..len).map(|k| v(k + 100) * 7.0).collect();
            let want = dot_fixed(&a, &b);
            assert_eq!(dot(&a, &b).to_bits(), want.to_bits(), "len {len}");
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    assert_eq!(unsafe { dot_avx2(&a, &b) }.to_bits(), want.to_bits());
                }
            }
            let full = len / LANES * LANES;
            let mut part = [0.0_f64; LANES];
            for k in 0..full {
                part[k % LANES] += a[k] * b[k];
            }
            // Neighbours first: ((p0 + p1) + (p2 + p3)) + ... as a balanced tree.
            let mut level: Vec<f64> = part.to_vec();
            while level.len() > 1 {
                level = level.chunks(2).map(|p| p[0] + p[1]).collect();
            }
            let mut sum = level[0];
            for k in full..len {
                sum += a[k] * b[k];
            }
            assert_eq!(want.to_bits(), sum.to_bits(), "len {len}");
        }
    }
}
