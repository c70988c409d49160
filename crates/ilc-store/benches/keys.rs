//! Parsing `job_key` texts, which merges and resumes do for every job of a folder:
//! [`parse_job_key_hex`] against the standard library's digit check and `u128::from_str_radix`
//! (the parser before session 19); and writing them, which every commit does for every job:
//! [`job_key_hex`] against `format!("{:032x}")`. The same 100,000 keys in the same process;
//! "elem/s" is keys per second.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ilc_store::{job_key_hex, parse_job_key_hex};
use std::hint::black_box;

/// The standard library's parse, as the store did it before.
fn std_parse(text: &str) -> Option<u128> {
    if text.len() != 32 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    u128::from_str_radix(text, 16).ok()
}

fn keys(c: &mut Criterion) {
    // Keys spread over the whole range, as BLAKE3 keys are (an odd multiplier permutes u128).
    let texts: Vec<String> = (0..100_000u128)
        .map(|i| job_key_hex(i.wrapping_mul(0x9e37_79b9_7f4a_7c15_f39c_c060_5ced_c835)))
        .collect();
    let mut group = c.benchmark_group("job_key_parse");
    group.throughput(Throughput::Elements(texts.len() as u64));
    group.bench_function("parse_job_key_hex", |b| {
        b.iter(|| {
            let mut x = 0u128;
            for t in &texts {
                x ^= parse_job_key_hex(black_box(t)).unwrap();
            }
            x
        })
    });
    group.bench_function("std_from_str_radix", |b| {
        b.iter(|| {
            let mut x = 0u128;
            for t in &texts {
                x ^= std_parse(black_box(t)).unwrap();
            }
            x
        })
    });
    let keys: Vec<u128> = texts
        .iter()
        .map(|t| parse_job_key_hex(t).unwrap())
        .collect();
    group.bench_function("job_key_hex", |b| {
        b.iter(|| {
            keys.iter()
                .map(|&k| job_key_hex(black_box(k)).len())
                .sum::<usize>()
        })
    });
    group.bench_function("format_032x", |b| {
        b.iter(|| {
            let f = |k: u128| format!("{k:032x}").len();
            keys.iter().map(|&k| f(black_box(k))).sum::<usize>()
        })
    });
    group.finish();
}

criterion_group!(benches, keys);
criterion_main!(benches);
