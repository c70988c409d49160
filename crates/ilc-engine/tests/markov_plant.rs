//! A `kind = "markov"` plant run by the executor: a plant given by the Markov parameters of a
//! state-space model (inline, or from a CSV or .npy file) gives every job's outcome of that
//! model, bit for bit on the dense and FFT kernels (the same Markov blocks reach ilc-core) and
//! to 1e-9 against the state-space recursion, which never forms a Markov parameter.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use faer::Mat;
use ilc_core::{markov_parameters, ContinuousPlant, DiscretePlant, JobOutcome};
use ilc_engine::{EngineOptions, Event, Executor};
use ilc_study::Study;

/// E3 on N = 101 samples at dt = 0.01, the fast law on a 3 x 2 x 2 gain grid (K2 = 0 and
/// K2 != 0). No perturbation: job seeds derive from job keys, which differ between the two
/// ways of writing the plant (tests/markov_operator.rs in ilc-core compares noisy runs with
/// the same seeds).
fn study(kernel: &str, plant: &str) -> String {
    format!(
        r#"
[study]
name = "markov"
seed = 11
kernel = "{kernel}"

[sampling]
dt = 0.01
samples = 101

[[plants]]
name = "e3"
{plant}

[[references]]
name = "sine"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains.lp1 = [0.2, 0.5, 0.8]
gains.ld1 = [0.0, 0.05]
gains.lp2 = [0.0, 0.3]
gains.ld2 = 0.1

[run]
max_trials = 15
tolerance = 1e-12
stop_on_tolerance = false
norms = [1, 2, "inf"]
"#
    )
}

const E3_CONTINUOUS: &str = r#"kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]"#;

fn e3_discrete() -> DiscretePlant {
    ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(0.01)
    .unwrap()
}

/// Every outcome of a run, in plan order, with the kernel the engine chose.
fn run(text: &str, dir: &Path) -> Vec<JobOutcome> {
    let study = Study::from_toml(text, &dir.join("markov.toml"), dir).expect("valid study");
    let exec = Executor::new(&study, EngineOptions::default()).expect("executor");
    let mut out = Vec::new();
    exec.run(
        study.jobs(),
        |_| false,
        &AtomicBool::new(false),
        |ev| {
            if let Event::JobDone(r) = ev {
                assert!(r.error.is_none(), "{:?}", r.error);
                out.push((r.job.index, r.outcome.clone()));
            }
            Ok::<(), ()>(())
        },
    )
    .expect("run");
    out.sort_by_key(|(i, _)| *i);
    assert_eq!(out.len() as u64, study.job_count().unwrap());
    out.into_iter().map(|(_, o)| o).collect()
}

/// The outcome without the kernel name, bit for bit.
fn exact(o: &JobOutcome) -> String {
    let mut o = o.clone();
    o.kernel = "";
    format!("{o:?}")
}

/// Largest |a - b| / max|b| over every curve of every job (norms of the tracking error).
fn curve_gap(a: &[JobOutcome], b: &[JobOutcome]) -> f64 {
    let mut worst = 0.0_f64;
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.trials_run, y.trials_run);
        assert_eq!(x.termination, y.termination);
        for (cx, cy) in x.curves.iter().zip(&y.curves) {
            let scale = cy.iter().fold(1e-300_f64, |s, v| s.max(v.abs()));
            for (p, q) in cx.iter().zip(cy) {
                worst = worst.max((p - q).abs() / scale);
            }
        }
    }
    worst
}

fn csv_of(h: &Mat<f64>, m: usize, r: usize, time: bool) -> String {
    let mut s = String::new();
    if time {
        s.push_str("t,");
        s.push_str(
            &(0..m * r)
                .map(|k| format!("h{}{}", k / r, k % r))
                .collect::<Vec<_>>()
                .join(","),
        );
        s.push('\n');
    }
    for j in 0..h.nrows() / m {
        let mut cells = Vec::new();
        if time {
            cells.push(format!("{}", j as f64 * 0.01));
        }
        for a in 0..m {
            for b in 0..r {
                // Rust prints the shortest representation that reads back to the same bits.
                cells.push(format!("{}", h[(j * m + a, b)]));
            }
        }
        s.push_str(&cells.join(","));
        s.push('\n');
    }
    s
}

/// A 1-D little-endian float64 .npy file.
fn npy_of(h: &[f64]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({},), }}",
        h.len()
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in h {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

#[test]
fn markov_parameters_of_e3_run_as_e3() {
    let dir = tempfile::tempdir().unwrap();
    // 120 parameters: more than the 101 a trial needs (the rest are not read).
    let h = markov_parameters(&e3_discrete(), 120);
    let hv: Vec<f64> = (0..h.nrows()).map(|i| h[(i, 0)]).collect();
    std::fs::write(dir.path().join("h.csv"), csv_of(&h, 1, 1, true)).unwrap();
    std::fs::write(dir.path().join("h.npy"), npy_of(&hv)).unwrap();
    let inline = format!(
        "kind = \"markov\"\ndt = 0.01\nmarkov = [{}]",
        hv.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let csv = "kind = \"markov\"\ndt = 0.01\npath = \"h.csv\"".to_string();
    let npy = "kind = \"markov\"\ndt = 0.01\npath = \"h.npy\"".to_string();

    let ss_dense = run(&study("dense", E3_CONTINUOUS), dir.path());
    let ss_lanes = run(&study("state-space", E3_CONTINUOUS), dir.path());
    assert!(ss_lanes.iter().all(|o| o.kernel == "state-space"));
    assert!(ss_dense.iter().all(|o| o.trials_run == 15));
    for plant in [&inline, &csv, &npy] {
        for kernel in ["dense", "fft", "auto"] {
            let mk = run(&study(kernel, plant), dir.path());
            let expect = match kernel {
                "fft" => "fft",
                _ => "dense-lifted",
            };
            assert!(
                mk.iter().all(|o| o.kernel == expect),
                "{kernel}: {:?}",
                mk.iter().map(|o| o.kernel).collect::<Vec<_>>()
            );
            assert!(mk
                .iter()
                .all(|o| o.relative_degree == Some(0) && o.lead == 0));
            // The same Markov blocks reach ilc-core: the same bits as the state-space plant
            // on the same kernel.
            let same = if kernel == "fft" {
                run(&study("fft", E3_CONTINUOUS), dir.path())
            } else {
                ss_dense.clone()
            };
            for (a, b) in mk.iter().zip(&same) {
                assert_eq!(exact(a), exact(b), "{plant} on {kernel}");
            }
            // Independently, against the time-domain recursion.
            let gap = curve_gap(&mk, &ss_lanes);
            assert!(gap <= 1e-9, "{kernel}: {gap:e}");
        }
    }
}

#[test]
fn a_two_by_two_markov_file_reads_output_major() {
    // A 2-input, 2-output discrete plant with distinct entries in every block, so a transposed
    // or misplaced column would change the results.
    let a = [
        vec![0.5, 0.1, 0.0],
        vec![0.0, 0.3, 0.2],
        vec![0.1, 0.0, 0.6],
    ];
    let b = [vec![1.0, 0.2], vec![0.0, 0.7], vec![0.3, 0.0]];
    let c = [vec![1.0, 0.0, 0.4], vec![0.0, 0.5, 0.1]];
    let d = [vec![0.9, 0.05], vec![-0.1, 0.8]];
    let plant = DiscretePlant::from_rows(&a, &b, &c, &d, 0.01).unwrap();
    let h = markov_parameters(&plant, 101);
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("h2.csv"), csv_of(&h, 2, 2, false)).unwrap();
    let rows = |m: &[Vec<f64>]| {
        format!(
            "[{}]",
            m.iter()
                .map(|r| format!(
                    "[{}]",
                    r.iter()
                        .map(|x| format!("{x}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
                .collect::<Vec<_>>()
                .join(", ")
        )
    };
    let discrete = format!(
        "kind = \"discrete\"\ndt = 0.01\nAd = {}\nBd = {}\nC = {}\nD = {}",
        rows(&a),
        rows(&b),
        rows(&c),
        rows(&d)
    );
    let markov = "kind = \"markov\"\ndt = 0.01\npath = \"h2.csv\"\ninputs = 2";
    // The sine drives output 0; output 1 tracks zero.
    let ss = run(&study("dense", &discrete), dir.path());
    let mk = run(&study("dense", markov), dir.path());
    for (x, y) in mk.iter().zip(&ss) {
        assert_eq!(exact(x), exact(y));
    }
    let lanes = run(&study("state-space", &discrete), dir.path());
    let gap = curve_gap(&run(&study("fft", markov), dir.path()), &lanes);
    assert!(gap <= 1e-9, "{gap:e}");
}

#[test]
fn a_long_measured_response_runs_on_the_fft_kernel() {
    // N = 20,001 (a 10 s trial at 2 kHz) from a file of E3's Markov parameters: `auto` must
    // choose the FFT convolution (no state-space model, and the dense operator would be
    // 20,001^2 x 8 B x 3 = 9.6 GB), and agree with the state-space recursion on E3 itself.
    let n = 20_001;
    let plant = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(5e-4)
    .unwrap();
    let h = markov_parameters(&plant, n);
    let hv: Vec<f64> = (0..n).map(|i| h[(i, 0)]).collect();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("long.npy"), npy_of(&hv)).unwrap();
    let text = |kernel: &str, plant: &str| {
        study(kernel, plant)
            .replace("dt = 0.01\nsamples = 101", "dt = 5e-4\nsamples = 20001")
            .replace("max_trials = 15", "max_trials = 4")
    };
    let mk = run(
        &text("auto", "kind = \"markov\"\ndt = 5e-4\npath = \"long.npy\""),
        dir.path(),
    );
    assert!(mk.iter().all(|o| o.kernel == "fft"), "{:?}", mk[0].kernel);
    let lanes = run(&text("state-space", E3_CONTINUOUS), dir.path());
    let gap = curve_gap(&mk, &lanes);
    assert!(gap <= 1e-9, "{gap:e}");
}

#[test]
fn a_scaled_markov_plant_is_its_scaled_parameters() {
    // scale = { matrix = "H", by = [0.5, 2.0] } gives the jobs of the parameters multiplied by
    // each factor, bit for bit, family point by family point.
    let h = markov_parameters(&e3_discrete(), 101);
    let plant = |f: f64, scale: &str| {
        let list: Vec<String> = (0..h.nrows())
            .map(|i| format!("{}", h[(i, 0)] * f))
            .collect();
        format!(
            "kind = \"markov\"\ndt = 0.01\nmarkov = [{}]\n{scale}",
            list.join(", ")
        )
    };
    let dir = tempfile::tempdir().unwrap();
    let family = run(
        &study(
            "dense",
            &plant(1.0, "scale = { matrix = \"H\", by = [0.5, 2.0] }"),
        ),
        dir.path(),
    );
    assert_eq!(family.len(), 24);
    for (k, f) in [0.5, 2.0].into_iter().enumerate() {
        let alone = run(&study("dense", &plant(f, "")), dir.path());
        for (a, b) in family[12 * k..12 * (k + 1)].iter().zip(&alone) {
            assert_eq!(exact(a), exact(b), "factor {f}");
        }
    }
    // The factor changes the runs (a test that cannot fail would not).
    assert_ne!(exact(&family[0]), exact(&family[12]));
}
