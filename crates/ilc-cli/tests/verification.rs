//! The theorem-verification study (`studies/theorem-verification.toml`): its generator, and a
//! slice of it run through the binary.
//!
//! The study schema has no random-plant generator, so the study's plant tables are written by
//! [`generate_study`] below (seeded; the committed file must be exactly what it writes, see
//! `committed_study_is_the_generators_output`). Regenerate with
//!
//! ```text
//! ILC_REGENERATE=1 cargo test -p ilc-cli --test verification committed_study
//! ```
//!
//! `slice_obeys_the_rederived_bound` runs one shard (about 1/40) of the study and checks the
//! theorem's inequality ||e_{k+1}||_p <= rho_bar max(||e_{k-1}||_p, ||e_k||_p) against what the
//! trials did, for both rho_bar formulas (ilc-math.md section 5).

use std::fmt::Write as _;
use std::path::PathBuf;

use assert_cmd::Command;
use ilc_store::{JobRow, ResultsReader};

/// Path of the committed study.
fn study_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../studies/theorem-verification.toml")
}

/// The seed of the plant draws (not the engine's seed: the engine draws nothing here).
const PLANT_SEED: u64 = 0x1C_2024_0601;
/// SISO plants per order (half stable, half unstable), orders 2, 3, 4.
const SISO_PER_ORDER: usize = 16;
/// MIMO (2 x 2) plants per order (half stable, half unstable), orders 2, 3, 4.
const MIMO_PER_ORDER: usize = 4;
/// Horizon used when sizing the kernels (equals the study's horizon).
const HORIZON: f64 = 1.0;

/// splitmix64: a small, fully specified generator, so the study can be regenerated anywhere.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform on [a, b).
    fn uniform(&mut self, a: f64, b: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        a + (b - a) * u
    }
    /// Log-uniform on [a, b).
    fn log_uniform(&mut self, a: f64, b: f64) -> f64 {
        self.uniform(a.ln(), b.ln()).exp()
    }
    /// Uniform on [-1, -0.2) U [0.2, 1): entries of B and C kept away from zero.
    fn signed(&mut self) -> f64 {
        let m = self.uniform(0.2, 1.0);
        if self.next_u64() & 1 == 0 {
            m
        } else {
            -m
        }
    }
}

/// A pole: real (`im == 0`) or a complex pair re +- i im.
#[derive(Clone, Copy)]
struct Pole {
    re: f64,
    im: f64,
}

/// Poles of an order-n plant: unstable plants get exactly one unstable real pole or pair
/// (real part in [0.2, 1.5]); all others have real parts in [-6, -0.3].
fn draw_poles(rng: &mut Rng, n: usize, unstable: bool) -> Vec<Pole> {
    let mut poles = Vec::new();
    let mut left = n;
    let mut first = true;
    while left > 0 {
        let re = if unstable && first {
            rng.uniform(0.2, 1.5)
        } else {
            rng.uniform(-6.0, -0.3)
        };
        first = false;
        if left >= 2 && rng.uniform(0.0, 1.0) < 0.5 {
            poles.push(Pole {
                re,
                im: rng.uniform(0.5, 8.0),
            });
            left -= 2;
        } else {
            poles.push(Pole { re, im: 0.0 });
            left -= 1;
        }
    }
    poles
}

/// Monic polynomial (descending powers) with these roots.
fn poly_from_poles(poles: &[Pole]) -> Vec<f64> {
    let mut p = vec![1.0];
    let mul = |p: &[f64], f: &[f64]| {
        let mut out = vec![0.0; p.len() + f.len() - 1];
        for (i, a) in p.iter().enumerate() {
            for (j, b) in f.iter().enumerate() {
                out[i + j] += a * b;
            }
        }
        out
    };
    for q in poles {
        p = if q.im == 0.0 {
            mul(&p, &[1.0, -q.re])
        } else {
            mul(&p, &[1.0, -2.0 * q.re, q.re * q.re + q.im * q.im])
        };
    }
    p
}

/// Real modal form of the poles: 1 x 1 blocks and [[re, im], [-im, re]] blocks.
fn modal_matrix(poles: &[Pole], n: usize) -> Vec<Vec<f64>> {
    let mut a = vec![vec![0.0; n]; n];
    let mut i = 0;
    for q in poles {
        if q.im == 0.0 {
            a[i][i] = q.re;
            i += 1;
        } else {
            a[i][i] = q.re;
            a[i][i + 1] = q.im;
            a[i + 1][i] = -q.im;
            a[i + 1][i + 1] = q.re;
            i += 2;
        }
    }
    a
}

fn matmul(a: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let (n, m, k) = (a.len(), b[0].len(), b.len());
    (0..n)
        .map(|i| {
            (0..m)
                .map(|j| (0..k).map(|l| a[i][l] * b[l][j]).sum())
                .collect()
        })
        .collect()
}

fn axpy(y: &[Vec<f64>], h: f64, x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    y.iter()
        .zip(x)
        .map(|(r, s)| r.iter().zip(s).map(|(a, b)| a + h * b).collect())
        .collect()
}

/// int_0^T ||C e^(A t) B||_inf dt (max row sum), by RK4 on X' = A X, X(0) = B, and the
/// trapezoid rule, step 1e-3. Only sizes the kernels of the drawn plants (the engine computes
/// the exact discrete kernel norm itself).
fn kernel_l1(a: &[Vec<f64>], b: &[Vec<f64>], c: &[Vec<f64>], t_end: f64) -> f64 {
    let h = 1e-3;
    let steps = (t_end / h).round() as usize;
    let norm = |x: &[Vec<f64>]| {
        matmul(c, x)
            .iter()
            .map(|r| r.iter().map(|v| v.abs()).sum::<f64>())
            .fold(0.0, f64::max)
    };
    let mut x = b.to_vec();
    let mut prev = norm(&x);
    let mut total = 0.0;
    for _ in 0..steps {
        let k1 = matmul(a, &x);
        let k2 = matmul(a, &axpy(&x, h / 2.0, &k1));
        let k3 = matmul(a, &axpy(&x, h / 2.0, &k2));
        let k4 = matmul(a, &axpy(&x, h, &k3));
        for i in 0..x.len() {
            for j in 0..x[0].len() {
                x[i][j] += h / 6.0 * (k1[i][j] + 2.0 * k2[i][j] + 2.0 * k3[i][j] + k4[i][j]);
            }
        }
        let cur = norm(&x);
        total += h * (prev + cur) / 2.0;
        prev = cur;
    }
    total
}

/// A number with 6 significant digits, written the shortest way (valid TOML).
fn num(v: f64) -> String {
    let r: f64 = format!("{v:.5e}").parse().expect("formatted float parses");
    if r == 0.0 {
        "0".to_string()
    } else {
        format!("{r}")
    }
}

fn row(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| num(*x)).collect();
    format!("[{}]", items.join(", "))
}

fn matrix(m: &[Vec<f64>]) -> String {
    let rows: Vec<String> = m.iter().map(|r| row(r)).collect();
    format!("[{}]", rows.join(", "))
}

/// Writes the whole study file.
fn generate_study() -> String {
    let mut rng = Rng(PLANT_SEED);
    let mut s = String::new();
    s.push_str(HEADER);
    // SISO: G(s) = D + K q(s)/den(s), with K sizing the kernel: int_0^T |g| = r D, r
    // log-uniform in [0.02, 3] (so min over gains of rho_bar, about r, lands on both sides of 1).
    for n in 2..=4usize {
        for i in 0..SISO_PER_ORDER {
            let unstable = i % 2 == 1;
            let poles = draw_poles(&mut rng, n, unstable);
            let den = poly_from_poles(&poles);
            let d = rng.uniform(0.5, 2.0);
            let q: Vec<f64> = (0..n).map(|_| rng.signed()).collect(); // ascending powers
            let r = rng.log_uniform(0.02, 3.0);
            // Companion realisation of q/den (as the engine realises transfer functions).
            let mut a = vec![vec![0.0; n]; n];
            for (k, row) in a.iter_mut().enumerate().take(n - 1) {
                row[k + 1] = 1.0;
            }
            for k in 0..n {
                a[n - 1][k] = -den[n - k];
            }
            let mut b = vec![vec![0.0]; n];
            b[n - 1][0] = 1.0;
            let c = vec![q.clone()];
            let k = r * d / kernel_l1(&a, &b, &c, HORIZON);
            // num = d den + K q (descending powers, q padded to degree n).
            let mut numer: Vec<f64> = den.iter().map(|x| d * x).collect();
            for (j, qj) in q.iter().enumerate() {
                numer[n - j] += k * qj;
            }
            let kind = if unstable { "unstable" } else { "stable" };
            let _ = writeln!(
                s,
                "\n[[plants]]   # order {n}, {kind}, D = {}, kernel/D ~ {:.3}, poles {}",
                num(d),
                r,
                describe(&poles)
            );
            let _ = writeln!(s, "name = \"siso-n{n}-{kind}-{i:02}\"");
            let _ = writeln!(s, "kind = \"transfer-function\"");
            let _ = writeln!(s, "num = {}", row(&numer));
            let _ = writeln!(s, "den = {}", row(&den));
        }
    }
    // MIMO 2 x 2: A in real modal form, B, C with entries in +-[0.2, 1), C scaled so that
    // int_0^T ||C e^(At) B||_inf = r min(d1, d2); D = diag(d1, d2) plus off-diagonals up to
    // 0.3 min(d1, d2).
    for n in 2..=4usize {
        for i in 0..MIMO_PER_ORDER {
            let unstable = i % 2 == 1;
            let poles = draw_poles(&mut rng, n, unstable);
            let a = modal_matrix(&poles, n);
            let b: Vec<Vec<f64>> = (0..n).map(|_| vec![rng.signed(), rng.signed()]).collect();
            let mut c: Vec<Vec<f64>> = (0..2)
                .map(|_| (0..n).map(|_| rng.signed()).collect())
                .collect();
            let (d1, d2) = (rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0));
            let off = 0.3 * d1.min(d2);
            let dm = vec![
                vec![d1, rng.uniform(-off, off)],
                vec![rng.uniform(-off, off), d2],
            ];
            let r = rng.log_uniform(0.02, 3.0);
            let k = r * d1.min(d2) / kernel_l1(&a, &b, &c, HORIZON);
            for rw in c.iter_mut() {
                for v in rw.iter_mut() {
                    *v *= k;
                }
            }
            let kind = if unstable { "unstable" } else { "stable" };
            let _ = writeln!(
                s,
                "\n[[plants]]   # 2 x 2, order {n}, {kind}, kernel/min(d) ~ {:.3}, poles {}",
                r,
                describe(&poles)
            );
            let _ = writeln!(s, "name = \"mimo-n{n}-{kind}-{i:02}\"");
            let _ = writeln!(s, "kind = \"continuous\"");
            let _ = writeln!(s, "A = {}", matrix(&a));
            let _ = writeln!(s, "B = {}", matrix(&b));
            let _ = writeln!(s, "C = {}", matrix(&c));
            let _ = writeln!(s, "D = {}", matrix(&dm));
        }
    }
    s.push_str(FOOTER);
    s
}

fn describe(poles: &[Pole]) -> String {
    let parts: Vec<String> = poles
        .iter()
        .map(|p| {
            if p.im == 0.0 {
                format!("{:.2}", p.re)
            } else {
                format!("{:.2}+-{:.2}i", p.re, p.im)
            }
        })
        .collect();
    parts.join(", ")
}

const HEADER: &str = r#"# Theorem verification: does ||e_{k+1}||_p <= rho_bar max(||e_{k-1}||_p, ||e_k||_p) hold in
# every trial of every job where rho_bar < 1 and rho_minus > 0 (ilc-math.md section 5)? Which
# of the two rho_bar formulas do the trials obey: the re-derived one (K1 = Lp1 - Ld1 + Ld2, and
# for MIMO the valid lower bound 1/||(I + D K2)^-1||) or the printed one (rho_bar_paper)?
#
# GENERATED FILE: written by crates/ilc-cli/tests/verification.rs (generate_study, plant seed
# 0x1C20240601); a test fails if this file and the generator disagree. Regenerate with
#   ILC_REGENERATE=1 cargo test -p ilc-cli --test verification committed_study
# (the study schema has no random-plant generator, so the plants are listed one by one).
#
# Plants (60):
#  - 48 SISO transfer functions G(s) = D + K q(s)/den(s), orders 2, 3, 4 (16 each), half of
#    them with one unstable real pole or pair (real part in [0.2, 1.5]); stable poles have real
#    parts in [-6, -0.3], complex pairs imaginary parts in [0.5, 8]; D in [0.5, 2] (D > 0: the
#    bounds are unchanged by flipping the signs of D, the kernel and the gains together); K
#    sizes the kernel so that int_0^T |g| ~ r D with r log-uniform in [0.02, 3]: the smallest
#    rho_bar over gains (about r) falls on both sides of 1.
#  - 12 MIMO 2 x 2 plants in real modal form, orders 2, 3, 4 (4 each, half unstable), B and C
#    entries in +-[0.2, 1) (C then scaled the same way), D = diag(d1, d2) + off-diagonals up to
#    0.3 min(d1, d2). Scalar gains are multiples of the identity.
# Gains: the fast law over a 11 x 6 x 6 x 5 grid (lp1, ld1, lp2, ld2) = 1980 points, the
# open-loop difference law over 11 x 6 and the P-type law over 36 values: 2082 per plant,
# covering rho_bar < 1 and far beyond (negative and large K2, K1 up to 3/D), 124,920 jobs.
# Run: ilc-sweep run studies/theorem-verification.toml   (a minute or two on 2 cores)
# A slice is a test: crates/ilc-cli/tests/verification.rs (--shard 0/40).

[study]
name = "theorem-verification"
description = "seeded random SISO (orders 2-4, stable and unstable, D != 0) and 2 x 2 MIMO plants x gain grid: bound violations for both rho_bar formulas"
seed = 20240601

[sampling]
dt = 0.01
horizon = 1.0
"#;

const FOOTER: &str = r#"
[[references]]
name = "two-tone"
kind = "sum-of-sines"
offset = 0.2
terms = [
  { amplitude = 1.0, frequency = "1 Hz", phase = 0 },
  { amplitude = 0.5, frequency = "3 Hz", phase = 1.0 },
]

[[laws]]
law = "fast"
gains.lp1 = { linspace = [0.0, 2.5, 11] }
gains.ld1 = [-0.2, -0.05, 0.0, 0.05, 0.2, 0.5]
gains.lp2 = [0.0, 0.25, 0.5, 1.0, 2.0, 4.0]
gains.ld2 = [0.0, 0.1, 0.3, 0.6, 1.0]

[[laws]]
law = "open-loop-difference"
gains.lp1 = { linspace = [0.0, 2.5, 11] }
gains.ld1 = [-0.2, -0.05, 0.0, 0.05, 0.2, 0.5]

[[laws]]
law = "p-type"
gains.lp1 = { linspace = [-0.5, 3.0, 36] }

[run]
max_trials = 30
tolerance = 1e-10
tolerance_norm = "inf"
divergence = 1e8
norms = [1, 2, 3.5, "inf"]
e0 = "e1"
stop_on_tolerance = true

[output]
record = "summary"
"#;

#[test]
fn committed_study_is_the_generators_output() {
    let generated = generate_study();
    let path = study_path();
    if std::env::var_os("ILC_REGENERATE").is_some() {
        std::fs::write(&path, &generated).expect("writing studies/theorem-verification.toml");
        eprintln!("regenerated {}", path.display());
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} differs from what generate_study() writes; if the generator change is intended, run \
         ILC_REGENERATE=1 cargo test -p ilc-cli --test verification committed_study",
        path.display()
    );
}

#[test]
fn study_passes_check_and_has_at_least_100000_jobs() {
    let out = Command::cargo_bin("ilc-sweep")
        .unwrap()
        .arg("check")
        .arg(study_path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "ilc-sweep check failed: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let jobs: u64 = stdout
        .split("ok (")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no job count in `check` output: {stdout}"));
    assert_eq!(
        jobs, 124_920,
        "60 plants x (1980 + 66 + 36) gain points x 1 reference is the documented size"
    );
    assert!(jobs >= 100_000, "the issue asks for at least 100,000 jobs");
}

/// How many jobs of one kind, and what the theorem check found on them.
#[derive(Default, Debug)]
struct Tally {
    jobs: u64,
    rho_bar_below_1: u64,
    rho_bar_paper_below_1: u64,
    violations: u64,
    jobs_with_violations: u64,
    violations_paper: u64,
    jobs_with_violations_paper: u64,
    /// Jobs where the paper's rho_bar < 1 but the re-derived one is not.
    paper_only_below_1: u64,
    converged: u64,
    converged_with_rho_bar_below_1: u64,
    diverged: u64,
    spectral_below_1: u64,
    /// Jobs with spectral radius < 1 that diverged within the trial budget anyway (transients).
    spectral_below_1_diverged: u64,
    /// Jobs that reached the tolerance although their spectral radius is >= 1.
    converged_with_spectral_at_least_1: u64,
    /// Jobs whose `theorem_holds` column disagrees with rho_minus > 0 and rho_bar < 1.
    theorem_holds_mismatch: u64,
    ill_posed: u64,
}

impl Tally {
    fn add(&mut self, j: &JobRow) {
        self.jobs += 1;
        let ok =
            |rb: Option<f64>| rb.is_some_and(|v| v < 1.0) && j.rho_minus.is_some_and(|v| v > 0.0);
        let below = ok(j.rho_bar);
        self.rho_bar_below_1 += u64::from(below);
        // rho_bar_paper's own rho_minus (printed) is positive whenever its rho_bar is finite.
        let below_paper = j.rho_bar_paper.is_some_and(|v| v < 1.0);
        self.rho_bar_paper_below_1 += u64::from(below_paper);
        self.paper_only_below_1 += u64::from(below_paper && !below);
        let v = u64::from(j.violations.unwrap_or(0));
        let vp = u64::from(j.violations_paper.unwrap_or(0));
        self.violations += v;
        self.jobs_with_violations += u64::from(v > 0);
        self.violations_paper += vp;
        self.jobs_with_violations_paper += u64::from(vp > 0);
        self.converged += u64::from(j.converged);
        self.converged_with_rho_bar_below_1 += u64::from(j.converged && below);
        self.diverged += u64::from(j.diverged);
        let sr = j.spectral_radius.is_some_and(|s| s < 1.0);
        self.spectral_below_1 += u64::from(sr);
        self.spectral_below_1_diverged += u64::from(sr && j.diverged);
        self.converged_with_spectral_at_least_1 += u64::from(j.converged && !sr);
        self.theorem_holds_mismatch += u64::from(j.theorem_holds.is_some_and(|h| h != below));
        self.ill_posed += u64::from(j.termination == "ill_posed");
    }
}

#[test]
fn slice_obeys_the_rederived_bound() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("slice");
    let run = Command::cargo_bin("ilc-sweep")
        .unwrap()
        .args(["run", "--progress", "none", "--shard", "0/40", "--out"])
        .arg(&out)
        .arg(study_path())
        .env_remove("SLURM_ARRAY_TASK_ID")
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "ilc-sweep run of the slice failed ({:?}): {}",
        run.status.code(),
        String::from_utf8_lossy(&run.stderr)
    );
    let reader = ResultsReader::open(&out).expect("results folder of the slice");
    let (mut siso, mut mimo) = (Tally::default(), Tally::default());
    let mut worst_margin = f64::NEG_INFINITY; // max over rho_bar < 1 jobs of max_ratio - rho_bar
    let mut paper_examples = Vec::new();
    for row in reader.jobs() {
        let j = row.expect("jobs row");
        let t = if j.plant.starts_with("mimo") {
            &mut mimo
        } else {
            &mut siso
        };
        t.add(&j);
        if let (Some(rb), Some(rm), Some(mr)) = (j.rho_bar, j.rho_minus, j.max_ratio) {
            if rb < 1.0 && rm > 0.0 {
                worst_margin = worst_margin.max(mr - rb);
            }
        }
        if j.violations_paper.unwrap_or(0) > 0 && paper_examples.len() < 3 {
            paper_examples.push(format!(
                "{} {} lp1={:?} ld1={:?} lp2={:?} ld2={:?}: rho_bar={:?} rho_bar_paper={:?} max_ratio={:?}",
                j.plant, j.law, j.lp1, j.ld1, j.lp2, j.ld2, j.rho_bar, j.rho_bar_paper, j.max_ratio
            ));
        }
    }
    let total = siso.jobs + mimo.jobs;
    println!("verification slice (shard 0/40): {total} jobs");
    println!("  SISO: {siso:?}");
    println!("  MIMO: {mimo:?}");
    println!(
        "  jobs with rho_bar < 1: {} (SISO {}, MIMO {})",
        siso.rho_bar_below_1 + mimo.rho_bar_below_1,
        siso.rho_bar_below_1,
        mimo.rho_bar_below_1
    );
    println!(
        "  violations: re-derived rho_bar {}, printed rho_bar_paper {} (in {} jobs)",
        siso.violations + mimo.violations,
        siso.violations_paper + mimo.violations_paper,
        siso.jobs_with_violations_paper + mimo.jobs_with_violations_paper
    );
    println!("  largest max_ratio - rho_bar over rho_bar < 1 jobs: {worst_margin:.3e}");
    for e in &paper_examples {
        println!("  rho_bar_paper violated: {e}");
    }

    assert!(
        total >= 2_000,
        "a slice of 1/40 of 124,920 jobs should be about 3,100 jobs, got {total}"
    );
    // The sweep covers both sides of the condition.
    let below = siso.rho_bar_below_1 + mimo.rho_bar_below_1;
    assert!(
        below >= total / 50 && below <= total - total / 5,
        "the gain grid should put a real share of jobs on each side of rho_bar = 1, got {below} of {total}"
    );
    assert!(
        siso.rho_bar_below_1 > 0 && mimo.rho_bar_below_1 > 0,
        "both the SISO and the MIMO family should have jobs with rho_bar < 1"
    );
    // The theorem, re-derived: not one trial of one job breaks the inequality.
    assert_eq!(
        siso.violations + mimo.violations,
        0,
        "the re-derived rho_bar is a valid bound: no trial of a job with rho_bar < 1 may grow \
         by more than rho_bar over max(e_(k-1), e_k) in any recorded norm"
    );
    assert!(
        worst_margin <= 1e-6,
        "max_ratio must not exceed rho_bar where rho_bar < 1 (margin {worst_margin:e})"
    );
    assert_eq!(
        siso.theorem_holds_mismatch + mimo.theorem_holds_mismatch,
        0,
        "theorem_holds must be exactly rho_minus > 0 and rho_bar < 1"
    );
    // The exact asymptotic test (spectral radius) against the trials: spectral_radius < 1 is
    // necessary for convergence, so no job with spectral_radius >= 1 may reach the tolerance.
    assert_eq!(
        siso.converged_with_spectral_at_least_1 + mimo.converged_with_spectral_at_least_1,
        0,
        "a job with spectral_radius >= 1 reached the tolerance: the first-sample recursion says it cannot"
    );
    // The printed formula: the trials break it.
    let vp = siso.violations_paper + mimo.violations_paper;
    assert!(
        vp > 0,
        "the printed rho_bar_paper (K1 = Lp1 + Ld1 + Ld2) claims a contraction the trials do \
         not show: expected violations of it in this slice, found none"
    );
    assert!(
        siso.paper_only_below_1 > 0,
        "there are SISO jobs where only the printed formula claims rho_bar < 1"
    );
}
