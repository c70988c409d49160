//! The publication's examples E1-E4 (../shared/docs/paper-examples.md; studies/paper-*.toml)
//! and the two studies it motivates (lambda-vs-sup, initial-state-error), run through the
//! `ilc-sweep` binary. Every assertion states the claim it checks and asserts what the engine
//! actually finds; where a claim of the publication does not hold, the test asserts what does
//! (README.md, "What the examples show", quotes the same numbers).
//!
//! Bounds are also checked against closed forms derived here by hand (E3's kernel is
//! 2 e^(-2t), so its discrete Markov parameters are (1 - a) a^(j-1), a = e^(-2 dt); E1 and E2
//! have first Markov parameters given by the step response at t = dt), which is independent of
//! the engine's discretiser.
//!
//! The last tests run Python (the README's reader snippets and the notebook): they need
//! `$ILC_PYTHON` (a Python with polars, pandas, duckdb, matplotlib, nbconvert; see
//! tests/python-requirements.txt). Without it they are skipped with a message, except on CI
//! (`CI=true`), where they fail.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use assert_cmd::Command;
use ilc_store::{CurveRows, JobRow, ResultsReader, SignalRows};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn study(name: &str) -> PathBuf {
    repo().join("studies").join(format!("{name}.toml"))
}

fn cli() -> Command {
    let mut c = Command::cargo_bin("ilc-sweep").unwrap();
    for v in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
    ] {
        c.env_remove(v);
    }
    c
}

/// Runs `studies/<name>.toml` into `out` (which must not exist yet).
fn run_into(name: &str, out: &Path) {
    let r = cli()
        .args(["run", "--progress", "none", "--out"])
        .arg(out)
        .arg(study(name))
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "ilc-sweep run {name} failed ({:?}): {}",
        r.status.code(),
        String::from_utf8_lossy(&r.stderr)
    );
}

/// Everything a results folder holds, read back with the store's reader.
struct Results {
    _dir: tempfile::TempDir,
    jobs: Vec<JobRow>,
    curves: HashMap<u128, CurveRows>,
    signals: Vec<SignalRows>,
    norms: Vec<String>,
}

fn run_study(name: &str) -> Results {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join(name);
    run_into(name, &out);
    let reader = ResultsReader::open(&out).expect("results folder");
    let jobs: Vec<JobRow> = reader.jobs().map(|r| r.expect("jobs row")).collect();
    let curves = reader
        .curves()
        .map(|r| r.expect("curves rows"))
        .map(|c| (c.job_key, c))
        .collect();
    let signals = reader.signals().map(|r| r.expect("signal rows")).collect();
    let norms = reader.schemas().norms.names().to_vec();
    assert!(
        jobs.iter().all(|j| j.error.is_none()),
        "{name}: no job may fail"
    );
    Results {
        _dir: dir,
        jobs,
        curves,
        signals,
        norms,
    }
}

impl Results {
    /// The one job of `law` on the plant whose name starts with `plant`.
    fn job(&self, plant: &str, law: &str) -> &JobRow {
        let found: Vec<&JobRow> = self
            .jobs
            .iter()
            .filter(|j| j.plant.starts_with(plant) && j.law == law)
            .collect();
        assert_eq!(found.len(), 1, "expected one {law} job on {plant}");
        found[0]
    }

    /// A job's error curve in `norm` (`l2`, `linf`, `lambda_5`, ...): element k-1 is trial k.
    fn curve(&self, job: &JobRow, norm: &str) -> Vec<f64> {
        let k = self
            .norms
            .iter()
            .position(|n| n == norm)
            .unwrap_or_else(|| panic!("norm {norm} not recorded (have {:?})", self.norms));
        let c = &self.curves[&job.job_key];
        (1..=c.trials)
            .map(|t| c.trial(t, self.norms.len()).unwrap()[k])
            .collect()
    }

    fn signal(&self, job: &JobRow, trial: u32) -> &SignalRows {
        self.signals
            .iter()
            .find(|s| s.job_key == job.job_key && s.trial == trial)
            .unwrap_or_else(|| panic!("no signals of trial {trial} for {}", job.law))
    }
}

const LAWS: [&str; 3] = ["fast", "open-loop-difference", "p-type"];

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

/// Index of the smallest value (the trial of the best error is this + 1).
fn argmin(v: &[f64]) -> usize {
    (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap()
}

/// Closed-form bounds of a SISO plant whose Markov parameters are h_0 = d and h_j, j >= 1,
/// summing to `kappa1` (so kappa(K) = |K| kappa1), for the fast law's gains.
struct Closed {
    rho_minus: f64,
    rho_bar: f64,
    rho_bar_paper: f64,
    spectral_radius: f64,
}

fn closed_form(d: f64, h_lead: f64, kappa1: f64, g: [f64; 4]) -> Closed {
    let [lp1, ld1, lp2, ld2] = g;
    let (k1, k1p, k2) = (lp1 - ld1 + ld2, lp1 + ld1 + ld2, lp2 - ld2);
    let rho_minus = (1.0 + d * k2).abs() - kappa1 * k2.abs();
    let rho_1 = (h_lead * ld1).abs() + kappa1 * ld1.abs();
    let rho_2 = |k: f64| (1.0 - h_lead * k).abs() + kappa1 * k.abs();
    // (1 + d K2) mu^2 - (1 - h K1) mu + h Ld1 = 0
    let (a, b, c) = (1.0 + d * k2, -(1.0 - h_lead * k1), h_lead * ld1);
    let disc = b * b - 4.0 * a * c;
    let spectral_radius = if disc >= 0.0 {
        let s = disc.sqrt();
        ((-b + s) / (2.0 * a))
            .abs()
            .max(((-b - s) / (2.0 * a)).abs())
    } else {
        (c / a).abs().sqrt()
    };
    Closed {
        rho_minus,
        rho_bar: (rho_1 + rho_2(k1)) / rho_minus,
        rho_bar_paper: (rho_1 + rho_2(k1p)) / rho_minus,
        spectral_radius,
    }
}

fn gains(j: &JobRow) -> [f64; 4] {
    [
        j.lp1.unwrap_or(0.0),
        j.ld1.unwrap_or(0.0),
        j.lp2.unwrap_or(0.0),
        j.ld2.unwrap_or(0.0),
    ]
}

// ---------------------------------------------------------------------------------------------
// E3 and E4: the regular system
// ---------------------------------------------------------------------------------------------

/// E3's discrete kernel: h_j = (1 - a) a^(j-1), a = e^(-2 dt), so sum_{j=1}^{N-1} h_j = 1 - a^(N-1).
fn e3_kappa1(dt: f64, n: u32) -> f64 {
    1.0 - (-2.0 * dt * f64::from(n - 1)).exp()
}

#[test]
fn e3_regular_sine() {
    let r = run_study("paper-e3-regular-sine");
    assert_eq!(r.jobs.len(), 3, "E3 is one plant x three laws");
    let fast = r.job("regular", "fast");
    let old = r.job("regular", "open-loop-difference");
    let p = r.job("regular", "p-type");

    // The bounds, against the closed form (D = 1, kernel 2 e^(-2t)).
    let kappa1 = e3_kappa1(fast.dt, fast.n_samples);
    for j in [fast, old, p] {
        let c = closed_form(1.0, 1.0, kappa1, gains(j));
        assert!(
            close(j.rho_minus.unwrap(), c.rho_minus, 1e-10)
                && close(j.rho_bar.unwrap(), c.rho_bar, 1e-10)
                && close(j.rho_bar_paper.unwrap(), c.rho_bar_paper, 1e-10)
                && close(j.spectral_radius.unwrap(), c.spectral_radius, 1e-10),
            "{}: engine bounds (rho_minus {:?}, rho_bar {:?}, rho_bar_paper {:?}, spectral {:?}) \
             differ from the closed form ({}, {}, {}, {})",
            j.law,
            j.rho_minus,
            j.rho_bar,
            j.rho_bar_paper,
            j.spectral_radius,
            c.rho_minus,
            c.rho_bar,
            c.rho_bar_paper,
            c.spectral_radius
        );
        assert_eq!(j.lead, 0, "D != 0: no lead");
    }

    // Claim: "these gains satisfy the convergence condition". They do not.
    let rb = fast.rho_bar.unwrap();
    assert!(
        (1.18..1.20).contains(&rb) && fast.theorem_holds == Some(false),
        "publication claim fails: E3's fast-law gains give rho_bar = {rb:.4} > 1 (re-derived K1 = \
         Lp1 - Ld1 + Ld2 = 0.3), the sufficient condition does not hold"
    );
    let rbp = fast.rho_bar_paper.unwrap();
    assert!(
        rbp > 1.0,
        "nor with the printed K1 = Lp1 + Ld1 + Ld2 = 0.5: rho_bar_paper = {rbp:.4} > 1"
    );
    assert!(
        old.rho_bar.unwrap() > 1.0,
        "the open-loop difference law's rho_bar is {:.4} > 1 as well",
        old.rho_bar.unwrap()
    );
    let rp = p.rho_p_type.unwrap();
    assert!(
        rp < 1.0,
        "the P-type law with Lp1 = 0.3 satisfies its own Lp condition rho_P = |1 - D Lp1| + \
         kappa(Lp1) = {rp:.4} < 1 (barely)"
    );
    // The condition is sufficient, not necessary: all three laws converge, monotonically.
    for j in [fast, old, p] {
        assert!(
            j.spectral_radius.unwrap() < 1.0 && j.max_ratio.unwrap() < 1.0,
            "{}: spectral radius {:?} < 1 and every trial's error below the larger of the two \
             before it (max ratio {:?}) although rho_bar > 1",
            j.law,
            j.spectral_radius,
            j.max_ratio
        );
    }

    // Claim: in L2, at trials 1, 6, 8, 10, 15, fast < open-loop difference < P-type.
    let l2 = |j: &JobRow| r.curve(j, "l2");
    let (f, o, q) = (l2(fast), l2(old), l2(p));
    assert!(
        close(f[0], o[0], 1e-12) && close(o[0], q[0], 1e-12),
        "at trial 1 the three errors are equal ({}, {}, {}): every law runs the same initial \
         input u_1 = 0, so the publication's strict order cannot hold at trial 1",
        f[0],
        o[0],
        q[0]
    );
    assert!(
        close(o[1], q[1], 1e-12),
        "at trial 2 the open-loop difference law equals the P-type law ({} vs {}): with \
         e_0 := e_1 its difference term Ld1 (e_0 - e_1) vanishes in the first update",
        o[1],
        q[1]
    );
    for t in [6usize, 8, 10, 15] {
        assert!(
            f[t - 1] < o[t - 1] && o[t - 1] < q[t - 1],
            "claim holds at trial {t}: L2 errors fast {:.3e} < open-loop difference {:.3e} < \
             P-type {:.3e}",
            f[t - 1],
            o[t - 1],
            q[t - 1]
        );
    }

    // Claim: sup and L2 errors of the fast law go to zero.
    let sup = r.curve(fast, "linf");
    let last = f.len() - 1;
    assert_eq!(last + 1, 30, "30 trials recorded");
    assert!(
        f.windows(2).all(|w| w[1] < w[0]) && sup.windows(2).all(|w| w[1] < w[0]),
        "the fast law's L2 and sup errors fall in every trial"
    );
    assert!(
        f[last] < 1e-8 && sup[last] < 1e-8,
        "claim holds: the fast law's errors go to zero (trial 30: L2 {:.2e}, sup {:.2e})",
        f[last],
        sup[last]
    );
    assert!(
        f[last] < 1e-9 * f[0],
        "the L2 error falls by more than 9 orders of magnitude in 30 trials"
    );
    // "After about 20 trials the output tracks the reference."
    let tt = fast.trials_to_tol.expect("the fast law reaches 1e-6 in L2");
    assert!(
        (15..=25).contains(&tt),
        "claim holds: the fast law reaches L2 < 1e-6 at trial {tt} (about 20)"
    );
    assert!(
        old.trials_to_tol.is_none() && p.trials_to_tol.is_none(),
        "the two other laws do not reach 1e-6 in 30 trials (final L2: {:.2e}, {:.2e})",
        o[last],
        q[last]
    );
    // Signals: the recorded trials.
    for t in [1, 2, 6, 8, 10, 15, 20] {
        let s = r.signal(fast, t);
        assert_eq!(s.t.len(), 201, "N = T/dt + 1 = 201 samples");
    }
}

#[test]
fn e4_regular_square() {
    let r = run_study("paper-e4-regular-square");
    let fast = r.job("regular", "fast");
    let old = r.job("regular", "open-loop-difference");
    let p = r.job("regular", "p-type");
    assert!(
        fast.rho_bar.unwrap() > 1.0 && fast.theorem_holds == Some(false),
        "same plant and gains as E3: rho_bar = {:.4} > 1, the condition does not hold",
        fast.rho_bar.unwrap()
    );

    // Claim: by trial 15 the output follows the square wave closely (trials 2, 10, 15 shown).
    let max_err = |j: &JobRow, t: u32| {
        let s = r.signal(j, t);
        s.y.iter()
            .zip(&s.yd)
            .map(|(y, yd)| (y - yd).abs())
            .fold(0.0, f64::max)
    };
    let (e2, e10, e15) = (max_err(fast, 2), max_err(fast, 10), max_err(fast, 15));
    assert!(
        e2 > 0.1 && e10 < e2 && e15 < e10,
        "the fast law's largest tracking error falls over the shown trials: {e2:.3} (trial 2) > \
         {e10:.2e} (10) > {e15:.2e} (15)"
    );
    assert!(
        e15 < 1e-3,
        "claim holds: at trial 15 the output is within {e15:.1e} of the unit square wave \
         everywhere, jumps included (D != 0 lets the output jump)"
    );
    let s = r.signal(fast, 15);
    let sup = r.curve(fast, "linf")[14];
    assert!(
        close(sup, e15, 1e-9),
        "the signals table and the curves table agree on trial 15's sup error ({sup} vs {e15})"
    );
    let breaks = [0.4, 0.8, 1.2, 1.6];
    assert!(
        s.yd.iter().zip(&s.t).all(|(yd, t)| {
            let on = (0.4..0.8).contains(t) || (1.2..1.6).contains(t);
            let at_break = breaks.iter().any(|b| (t - b).abs() < 1e-9);
            // yd is stored as y + e, so equal to the square wave up to rounding
            at_break || (*yd - if on { 1.0 } else { 0.0 }).abs() < 1e-12
        }),
        "the recorded reference is the square wave (away from the breakpoints)"
    );
    // The order of the laws at trials 10 and 15 (as in E3).
    let l2 = |j: &JobRow| r.curve(j, "l2");
    let (f, o, q) = (l2(fast), l2(old), l2(p));
    for t in [10usize, 15] {
        assert!(
            f[t - 1] < o[t - 1] && o[t - 1] < q[t - 1],
            "trial {t}: L2 fast {:.2e} < open-loop difference {:.2e} < P-type {:.2e}",
            f[t - 1],
            o[t - 1],
            q[t - 1]
        );
    }
    let (me10, me15) = (max_err(p, 10), max_err(p, 15));
    assert!(
        me15 > 10.0 * e15 && me10 > 10.0 * e10,
        "the P-type law tracks far worse at trials 10 and 15 ({me10:.2e}, {me15:.2e})"
    );
}

// ---------------------------------------------------------------------------------------------
// E1: soft robotic arm (D = 0, lead 1)
// ---------------------------------------------------------------------------------------------

#[test]
fn e1_soft_robot() {
    let r = run_study("paper-e1-soft-robot");
    assert_eq!(r.jobs.len(), 6, "two plants x three laws");
    for j in &r.jobs {
        assert_eq!(j.lead, 1, "{}: D = 0, relative degree 1: lead 1", j.plant);
    }
    // First Markov parameters: printed C Bd = 0.09; identified (ZOH of the second-order model):
    // the unit-step response at t = dt, kappa (1 - e^(-delta w0 dt)(cos wd dt + delta/sqrt(1 -
    // delta^2) sin wd dt)).
    let (kappa, w0, delta, dt) = (7.91f64, 14.14f64, 0.31f64, 0.02f64);
    let wd = w0 * (1.0 - delta * delta).sqrt();
    let h1_ident = kappa
        * (1.0
            - (-delta * w0 * dt).exp()
                * ((wd * dt).cos() + delta / (1.0 - delta * delta).sqrt() * (wd * dt).sin()));
    for (plant, h1) in [
        ("soft-arm-printed", 0.09),
        ("soft-arm-identified", h1_ident),
    ] {
        for law in LAWS {
            let j = r.job(plant, law);
            let c = closed_form(0.0, h1, f64::NAN, gains(j));
            assert!(
                close(j.spectral_radius.unwrap(), c.spectral_radius, 1e-9),
                "{plant} {law}: spectral radius {:?}, closed form with h_1 = {h1:.5}: {}",
                j.spectral_radius,
                c.spectral_radius
            );
        }
    }
    assert!(
        (0.29..0.30).contains(&h1_ident),
        "the identified model's C Bd is {h1_ident:.4}, 3.3 times the printed 0.09"
    );

    let pr = |law| r.job("soft-arm-printed", law);
    let (fast, old, p) = (pr("fast"), pr("open-loop-difference"), pr("p-type"));
    let (f, o, q) = (r.curve(fast, "l2"), r.curve(old, "l2"), r.curve(p, "l2"));
    // The condition: far from holding.
    assert!(
        fast.rho_bar.unwrap() > 100.0 && fast.theorem_holds == Some(false),
        "printed model, fast law: rho_bar = {:.1} (rho_minus = {:.4}), nowhere near < 1",
        fast.rho_bar.unwrap(),
        fast.rho_minus.unwrap()
    );
    // Claim: the fast law reaches its error limit in about four trials, faster and more
    // accurate than the other two laws. What holds: its error is smallest at trial 2-4, it
    // reaches its smallest error early ...
    let best = argmin(&f) + 1;
    assert!(
        (2..=4).contains(&best),
        "the fast law's smallest L2 error is at trial {best} ({:.4})",
        f[best - 1]
    );
    for t in [2usize, 3] {
        assert!(
            f[t - 1] < o[t - 1] && f[t - 1] < q[t - 1],
            "trial {t}: fast law L2 {:.4} below open-loop difference {:.4} and P-type {:.4}",
            f[t - 1],
            o[t - 1],
            q[t - 1]
        );
    }
    let best_other = o.iter().chain(&q).copied().fold(f64::INFINITY, f64::min);
    assert!(
        f[best - 1] < best_other,
        "the fast law's best error {:.4} is below the best of the other two laws {best_other:.4}",
        f[best - 1]
    );
    // ... but that is no limit: the error then grows without bound within the 30 trials (a bad
    // learning transient: spectral radius 0.955 < 1, so it would converge after very many
    // trials), faster for the fast law than for the other two.
    let last = f.len() - 1;
    for (law, c) in [("fast", &f), ("open-loop-difference", &o), ("p-type", &q)] {
        let j = pr(law);
        assert!(
            c[last] > 100.0 * c[0] && j.spectral_radius.unwrap() < 1.0 && !j.converged,
            "publication claim fails for {law}: after its early dip the L2 error grows to \
             {:.3e} at trial 30 ({:.0}x trial 1) although the spectral radius {:.4} < 1",
            c[last],
            c[last] / c[0],
            j.spectral_radius.unwrap()
        );
    }
    assert!(
        f[last] > o[last] && f[last] > q[last],
        "at trial 30 the fast law is the worst of the three (L2 {:.3e} vs {:.3e}, {:.3e})",
        f[last],
        o[last],
        q[last]
    );

    // The identified model: learning makes the error worse from the first update on.
    for law in LAWS {
        let j = r.job("soft-arm-identified", law);
        let c = r.curve(j, "l2");
        assert!(
            argmin(&c) == 0 && c[last] > 1e5 * c[0],
            "identified model, {law}: the smallest error is trial 1's; by trial 30 it is {:.2e} \
             ({:.1e}x)",
            c[last],
            c[last] / c[0]
        );
    }
    let fi = r.job("soft-arm-identified", "fast");
    assert!(
        fi.rho_minus.unwrap() < 0.0 && fi.rho_bar == Some(f64::INFINITY),
        "identified model, fast law: rho_minus = {:.3} < 0, the theorem does not apply at all",
        fi.rho_minus.unwrap()
    );
}

// ---------------------------------------------------------------------------------------------
// E2: PMSM servo (D = 0, lead 1, dt = 0.001)
// ---------------------------------------------------------------------------------------------

#[test]
fn e2_pmsm() {
    let r = run_study("paper-e2-pmsm");
    let (a, b, dt) = (0.0001f64 / 0.004, 1.0f64 / 0.004, 0.001f64);
    // C Bd for A = [[0, 1], [0, -a]], B = [[0], [b]]: (b / a) (dt - (1 - e^(-a dt)) / a).
    let h1 = b / a * (dt - (1.0 - (-a * dt).exp()) / a);
    for law in LAWS {
        let j = r.job("pmsm", law);
        assert_eq!(j.lead, 1, "D = 0: lead 1");
        assert_eq!(j.n_samples, 1001, "dt = 0.001 s, T = 1 s");
        let c = closed_form(0.0, h1, f64::NAN, gains(j));
        assert!(
            close(j.spectral_radius.unwrap(), c.spectral_radius, 1e-9),
            "{law}: spectral radius {:?} vs closed form {} (h_1 = {h1:.4e})",
            j.spectral_radius,
            c.spectral_radius
        );
    }
    let (fast, old, p) = (
        r.job("pmsm", "fast"),
        r.job("pmsm", "open-loop-difference"),
        r.job("pmsm", "p-type"),
    );
    assert!(
        p.rho_bar.unwrap() > 50.0 && fast.rho_minus.unwrap() < 0.0,
        "the condition fails by far: P-type rho_bar {:.1}, fast law rho_minus {:.2} < 0",
        p.rho_bar.unwrap(),
        fast.rho_minus.unwrap()
    );
    let (f, o, q) = (r.curve(fast, "l2"), r.curve(old, "l2"), r.curve(p, "l2"));
    // Claim: at trial 10 the error is far below trial 2. It is far above.
    for (law, c) in [("fast", &f), ("open-loop-difference", &o), ("p-type", &q)] {
        assert!(
            c[9] > 100.0 * c[1],
            "publication claim fails for {law}: L2 error at trial 10 ({:.3e}) is more than 100x \
             trial 2's ({:.3e}), not far below it",
            c[9],
            c[1]
        );
        assert!(
            c[29] > 1e4 * c[0],
            "{law}: by trial 30 the L2 error has grown {:.1e}-fold",
            c[29] / c[0]
        );
    }
    // Claim: the fast law beats laws (4) and (5). Only in the first trials.
    for t in [2usize, 3, 4] {
        assert!(
            f[t - 1] < o[t - 1] && f[t - 1] < q[t - 1],
            "trial {t}: the fast law's L2 {:.3e} is below {:.3e} and {:.3e}",
            f[t - 1],
            o[t - 1],
            q[t - 1]
        );
    }
    assert!(
        f[29] > o[29] && f[29] > q[29],
        "publication claim fails: at trial 30 the fast law is the worst ({:.3e} vs {:.3e}, {:.3e})",
        f[29],
        o[29],
        q[29]
    );
    // Spectral radius 1 - 1e-4: asymptotic convergence only after ~1e5 trials.
    assert!(
        p.spectral_radius.unwrap() > 0.9998 && !p.converged && !p.diverged,
        "spectral radius {:.6}: the trials neither converge nor cross the 1e10 divergence \
         threshold within 30 trials",
        p.spectral_radius.unwrap()
    );
}

// ---------------------------------------------------------------------------------------------
// The studies the publication motivates
// ---------------------------------------------------------------------------------------------

#[test]
fn lambda_norm_hides_a_bad_transient() {
    let r = run_study("lambda-vs-sup");
    let j = r
        .jobs
        .iter()
        .find(|j| j.lp1 == Some(0.8))
        .expect("the Lp1 = 0.8 job");
    let sup = r.curve(j, "linf");
    let lam30 = r.curve(j, "lambda_30");
    let lam100 = r.curve(j, "lambda_100");
    let lam10 = r.curve(j, "lambda_10");
    assert!(
        (1.0 - 0.8f64).abs() < 1.0 && j.rho_p_type.unwrap() > 5.0,
        "classical lambda-norm condition |1 - D Lp1| = 0.2 < 1 holds, the Lp condition rho_P = \
         {:.2} fails",
        j.rho_p_type.unwrap()
    );
    // Monotone down to rounding level: once the norm is below 1e-12 of trial 1's (the error
    // converges to ~1e-18..1e-24 here, where each trial's last bits decide), steps are noise.
    for (name, c) in [("lambda = 30", &lam30), ("lambda = 100", &lam100)] {
        let floor = 1e-12 * c[0];
        assert!(
            c.windows(2).all(|w| w[1] <= w[0] || w[0] < floor),
            "the {name} norm of the error falls monotonically over all {} trials (down to \
             1e-12 of trial 1's)",
            c.len()
        );
        assert!(
            c[c.len() - 1] < floor,
            "the {name} norm reaches rounding level"
        );
    }
    assert!(
        lam10.windows(2).any(|w| w[1] > w[0]),
        "with lambda = 10 the weighting is too weak: that norm grows in some trial"
    );
    let peak = sup.iter().copied().fold(0.0, f64::max);
    let peak_trial = sup.iter().position(|v| *v == peak).unwrap() + 1;
    assert!(
        peak > 1000.0 * sup[0],
        "meanwhile the sup norm grows {:.0}-fold, to {peak:.1} at trial {peak_trial}",
        peak / sup[0]
    );
    assert!(
        j.converged && *sup.last().unwrap() < 1e-8,
        "and then converges: sup error {:.1e} at trial {}, first below 1e-8 at trial {:?}",
        sup.last().unwrap(),
        sup.len(),
        j.trials_to_tol
    );
    assert!(
        j.spectral_radius.unwrap() < 1.0,
        "spectral radius {:?} < 1: asymptotic convergence was never in doubt",
        j.spectral_radius
    );
}

#[test]
fn initial_state_error_leaves_a_floor_on_the_initial_interval() {
    let r = run_study("initial-state-error");
    assert_eq!(r.jobs.len(), 12, "2 plants x 2 laws x 3 replicates");
    let late = [20u32, 40];
    let mut e0 = HashMap::<&str, Vec<f64>>::new();
    for plant in ["regular", "delayed"] {
        let (mut early2, mut n_early, mut rest2, mut n_rest) = (0.0, 0usize, 0.0, 0usize);
        for j in r.jobs.iter().filter(|j| j.plant == plant) {
            assert!(
                !j.converged,
                "{plant} {}: a new random initial state every trial: never below 1e-6",
                j.law
            );
            for t in late {
                let s = r.signal(j, t);
                for (time, e) in s.t.iter().zip(&s.e) {
                    if *time < 0.5 {
                        early2 += e * e;
                        n_early += 1;
                    } else if *time >= 1.0 {
                        rest2 += e * e;
                        n_rest += 1;
                    }
                }
                e0.entry(plant).or_default().push(s.e[0]);
            }
        }
        let early = (early2 / n_early as f64).sqrt();
        let rest = (rest2 / n_rest as f64).sqrt();
        assert!(
            early > 3.0 * rest,
            "{plant}: in trials 20 and 40 the RMS error on [0, 0.5) s is {early:.3e}, more than \
             3x the RMS on [1, 2] s ({rest:.3e}): the floor sits on the initial interval"
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (reg, del) = (mean(&e0["regular"]), mean(&e0["delayed"]));
    assert!(
        (del + 0.4).abs() < 0.1 && e0["delayed"].iter().all(|e| *e < -0.1),
        "D = 0: e_k(0) = -C x_k(0) cannot be learnt; it stays near -C x0 = -0.4 (mean {del:.3}, \
         values {:?})",
        e0["delayed"]
    );
    assert!(
        reg.abs() < 0.1,
        "D != 0: the constant offset is learnt away at t = 0, only the random part remains \
         (mean e_k(0) = {reg:.3})"
    );
}

#[test]
fn quickstart_runs_and_records_what_the_readme_says() {
    let r = run_study("quickstart");
    assert_eq!(r.jobs.len(), 3, "fast, open-loop difference, P-type");
    assert_eq!(
        r.norms,
        ["l1", "l2", "linf", "lambda_5"],
        "curves in L1, L2, sup and lambda = 5"
    );
    for law in LAWS {
        let j = r.job("regular", law);
        for t in [1, 2, 10, 15] {
            r.signal(j, t);
        }
        assert_eq!(r.curves[&j.job_key].trials, 25, "{law}: 25 trials");
    }
    assert_eq!(
        r.signals.len(),
        12,
        "signals of trials 1, 2, 10, 15 of three laws"
    );
}

// ---------------------------------------------------------------------------------------------
// Python: README snippets and the notebook
// ---------------------------------------------------------------------------------------------

/// `$ILC_PYTHON`, or None (skip, loudly) locally; on CI (`CI=true`) a missing interpreter fails.
fn python(test: &str) -> Option<PathBuf> {
    match std::env::var_os("ILC_PYTHON") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            if std::env::var("CI").is_ok_and(|v| v == "true") {
                panic!(
                    "{test}: ILC_PYTHON is not set on CI; scripts/test-all.sh sets it to the \
                     venv it creates from tests/python-requirements.txt"
                );
            }
            eprintln!(
                "SKIPPED {test}: set ILC_PYTHON to a Python with the packages of \
                 tests/python-requirements.txt (scripts/test-all.sh does)"
            );
            None
        }
    }
}

/// The fenced ```python blocks between `<!-- reading:start -->` and `<!-- reading:end -->`.
fn readme_snippets() -> Vec<String> {
    let text = std::fs::read_to_string(repo().join("README.md")).expect("README.md");
    let start = text
        .find("<!-- reading:start -->")
        .expect("README.md has a <!-- reading:start --> marker");
    let end = text
        .find("<!-- reading:end -->")
        .expect("README.md has a <!-- reading:end --> marker");
    let section = &text[start..end];
    let mut out = Vec::new();
    let mut rest = section;
    while let Some(i) = rest.find("```python\n") {
        let body = &rest[i + "```python\n".len()..];
        let j = body.find("\n```").expect("closed code block");
        out.push(body[..j].to_string());
        rest = &body[j + 4..];
    }
    out
}

/// Appended to each snippet: the snippet must leave `l2`, the L2 error of every law at trials
/// 1, 6, 8, 10, 15 in long form (columns law, trial, err_l2); this converts it to records and
/// compares them with the values the Rust reader found.
const SNIPPET_CHECK: &str = r#"
import json as _json, math as _math, os as _os
def _records(t):
    if hasattr(t, "fetchall"):
        cols = [d[0] for d in t.description]     # DuckDB relation
        return [dict(zip(cols, r)) for r in t.fetchall()]
    if hasattr(t, "to_dicts"):
        return t.to_dicts()                      # Polars
    return t.to_dict("records")                  # pandas
_want = _json.load(open(_os.environ["ILC_EXPECTED"]))
_got = {(str(r["law"]), int(r["trial"])): float(r["err_l2"]) for r in _records(l2)}
assert len(_got) == len(_want), f"snippet table has {len(_got)} rows, expected {len(_want)}"
for _k, _v in _want.items():
    _law, _trial = _k.split("|")
    _g = _got[(_law, int(_trial))]
    assert _math.isclose(_g, _v, rel_tol=1e-12), (_k, _g, _v)
print("snippet check ok:", len(_got), "rows")
"#;

#[test]
fn readme_reader_snippets_run_against_a_quickstart_run() {
    let snippets = readme_snippets();
    let libs: Vec<&str> = snippets
        .iter()
        .map(|s| {
            if s.contains("import duckdb") {
                "duckdb"
            } else if s.contains("import polars") {
                "polars"
            } else if s.contains("import pandas") {
                "pandas"
            } else {
                "other"
            }
        })
        .collect();
    for lib in ["pandas", "polars", "duckdb"] {
        assert!(
            libs.contains(&lib),
            "README 'Reading the results' needs a {lib} snippet (found {libs:?})"
        );
    }
    let Some(py) = python("readme_reader_snippets_run_against_a_quickstart_run") else {
        return;
    };
    // A quickstart run where the snippets look for it: results/quickstart under the cwd.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results").join("quickstart");
    run_into("quickstart", &out);
    let reader = ResultsReader::open(&out).unwrap();
    let norms = reader.schemas().norms.names().to_vec();
    let k = norms.iter().position(|n| n == "l2").unwrap();
    let jobs: Vec<JobRow> = reader.jobs().map(Result::unwrap).collect();
    let mut want = serde_json::Map::new();
    for c in reader.curves().map(Result::unwrap) {
        let law = &jobs.iter().find(|j| j.job_key == c.job_key).unwrap().law;
        for t in [1u32, 6, 8, 10, 15] {
            want.insert(
                format!("{law}|{t}"),
                serde_json::json!(c.trial(t, norms.len()).unwrap()[k]),
            );
        }
    }
    let expected = dir.path().join("expected.json");
    std::fs::write(&expected, serde_json::Value::Object(want).to_string()).unwrap();
    for (i, (s, lib)) in snippets.iter().zip(&libs).enumerate() {
        let path = dir.path().join(format!("snippet_{i}_{lib}.py"));
        std::fs::write(&path, format!("{s}\n{SNIPPET_CHECK}")).unwrap();
        let r = std::process::Command::new(&py)
            .arg(&path)
            .current_dir(dir.path())
            .env("ILC_EXPECTED", &expected)
            .env("MPLBACKEND", "Agg")
            .output()
            .unwrap();
        assert!(
            r.status.success(),
            "README snippet {i} ({lib}) failed:\n--- snippet ---\n{s}\n--- stdout ---\n{}\n--- \
             stderr ---\n{}",
            String::from_utf8_lossy(&r.stdout),
            String::from_utf8_lossy(&r.stderr)
        );
        assert!(
            String::from_utf8_lossy(&r.stdout).contains("snippet check ok: 15 rows"),
            "snippet {i} ({lib}): its `l2` table must hold 3 laws x 5 trials"
        );
    }
}

#[test]
fn theorem_map_notebook_executes_headless() {
    let nb = repo().join("studies/notebooks/theorem-map.ipynb");
    assert!(nb.exists(), "{} is missing", nb.display());
    let Some(py) = python("theorem_map_notebook_executes_headless") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let results = dir.path().join("results");
    for s in [
        "theorem-map",
        "paper-e3-regular-sine",
        "paper-e4-regular-square",
    ] {
        run_into(s, &results.join(s));
    }
    let executed = dir.path().join("executed.ipynb");
    let r = std::process::Command::new(&py)
        .args(["-m", "nbconvert", "--to", "notebook", "--execute"])
        .arg("--output")
        .arg(&executed)
        .arg(&nb)
        .env("ILC_RESULTS", &results)
        // ipykernel's inline backend draws the figures; a non-interactive MPLBACKEND would
        // replace it and leave the notebook without images.
        .env_remove("MPLBACKEND")
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "nbconvert --execute of the notebook failed:\n{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let out: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&executed).unwrap()).unwrap();
    let images = out["cells"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|c| c["outputs"].as_array().cloned().unwrap_or_default())
        .filter(|o| o["data"]["image/png"].is_string())
        .count();
    assert!(
        images >= 3,
        "the notebook draws the gain-map heatmap, E3's error curves and E4's tracking: {images} images"
    );
}
