//! Planner behaviour: counts, order, keys, seeds, shards, and a 10^9-job study.

use std::collections::HashSet;
use std::path::Path;
use std::time::Instant;

use ilc_study::{EstimateBasis, JobKey, Shard, Study};

fn load(text: &str) -> Study {
    Study::from_toml(text, Path::new("t.toml"), Path::new("."))
        .unwrap_or_else(|e| panic!("{e}\n{text}"))
}

const E3: &str = r#"
[study]
name = "e3"

[sampling]
dt = 0.01
horizon = 2.0

[[plants]]
name = "regular"
kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]

[[references]]
name = "sine"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }
"#;

fn keys(s: &Study) -> Vec<JobKey> {
    s.jobs().map(|j| j.key).collect()
}

#[test]
fn minimal_example_study_is_valid_and_its_keys_are_pinned() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies/examples/minimal.toml");
    let s = Study::from_file(&path).unwrap();
    assert_eq!(s.job_count().unwrap(), 6);
    let jobs: Vec<_> = s.jobs().collect();
    assert_eq!(jobs.len(), 6);
    assert_eq!(jobs[0].sampling.n_samples, 201);
    assert_eq!(s.output.dir, Path::new("results/minimal"));
    // The canonical form is part of the results' identity: if this snapshot changes, every
    // stored result becomes unreachable, so bump SEMANTICS_VERSION deliberately or revert.
    let listing: Vec<String> = jobs
        .iter()
        .map(|j| format!("{} {} {} {:?}", j.index, j.key, j.law, j.gains))
        .collect();
    insta::assert_snapshot!(listing.join("\n"));
}

#[test]
fn order_is_plants_then_references_then_laws_then_gains_then_replicates() {
    let text = E3
        .replace(
            "[[laws]]",
            "[[references]]\nname = \"ramp\"\nkind = \"ramp\"\nslope = 1\n\n[[laws]]",
        )
        .replace("lp1 = 0.3,", "lp1 = [0.3, 0.4],")
        + "\n[perturbation]\nnoise_sigma = 0.01\nreplicates = 2\nseed = 5\n";
    let s = load(&text);
    let jobs: Vec<_> = s.jobs().collect();
    assert_eq!(jobs.len(), 8);
    let shape: Vec<(usize, Option<f64>, u32)> = jobs
        .iter()
        .map(|j| (j.reference_index, j.gains.lp1, j.replicate))
        .collect();
    assert_eq!(
        shape,
        vec![
            (0, Some(0.3), 0),
            (0, Some(0.3), 1),
            (0, Some(0.4), 0),
            (0, Some(0.4), 1),
            (1, Some(0.3), 0),
            (1, Some(0.3), 1),
            (1, Some(0.4), 0),
            (1, Some(0.4), 1),
        ]
    );
    assert!(jobs.iter().enumerate().all(|(i, j)| j.index == i as u64));
    // replicates differ in key and seed; seeds are reproducible
    assert_ne!(jobs[0].key, jobs[1].key);
    assert_ne!(jobs[0].seed, jobs[1].seed);
    let again: Vec<u64> = load(&text).jobs().map(|j| j.seed).collect();
    assert_eq!(again, jobs.iter().map(|j| j.seed).collect::<Vec<_>>());
}

#[test]
fn counting_with_constraints_matches_iteration() {
    let text = E3.replace(
        "gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }",
        "constraints = [\"lp2 <= lp1\", \"k2 > 0 or ld1 > 0.15\"]\nzip = [[\"ld1\", \"ld2\"]]\n\
         gains = { lp1 = { linspace = [0, 1, 11] }, lp2 = { range = [0, 1, 0.25] }, ld1 = [0.1, 0.2], ld2 = [0.05, 0.0] }",
    );
    let s = load(&text);
    let n = s.job_count().unwrap();
    let jobs: Vec<_> = s.jobs().collect();
    assert_eq!(n, jobs.len() as u64);
    // brute force over the product
    let mut expect = 0;
    for i in 0..11 {
        let lp1 = if i == 10 { 1.0 } else { i as f64 / 10.0 };
        for k in 0..5 {
            let lp2 = k as f64 * 0.25;
            for (ld1, ld2) in [(0.1, 0.05), (0.2, 0.0)] {
                let k2: f64 = lp2 - ld2;
                if lp2 <= lp1 && (k2 > 0.0 || ld1 > 0.15) {
                    expect += 1;
                }
            }
        }
    }
    assert_eq!(n, expect);
    assert!(jobs
        .iter()
        .all(|j| j.gains.lp2.unwrap() <= j.gains.lp1.unwrap()));
    assert_eq!(
        keys(&s).into_iter().collect::<HashSet<_>>().len(),
        jobs.len()
    );
}

#[test]
fn second_order_family_and_sampling_grid_expand_as_a_product() {
    let text = r#"
[study]
name = "arm"
[sampling]
horizon = 1.0
[[plants]]
name = "arm"
kind = "second-order"
kappa = { linspace = [7, 9, 3] }
w0 = 14.14
delta = [0.2, 0.31]
dt = [0.02, 0.01]
[[references]]
name = "sine"
kind = "sine"
amplitude = "30 deg"
frequency = "1 Hz"
[[laws]]
law = "p-type"
gains.lp1 = 0.5
"#;
    let s = load(text);
    assert_eq!(s.job_count().unwrap(), 3 * 2 * 2);
    let jobs: Vec<_> = s.jobs().collect();
    assert_eq!(jobs.len(), 12);
    assert_eq!(
        jobs[0].plant.params,
        vec![
            ("kappa".into(), 7.0),
            ("w0".into(), 14.14),
            ("delta".into(), 0.2)
        ]
    );
    assert_eq!(
        (jobs[0].sampling.dt, jobs[0].sampling.n_samples),
        (0.02, 51)
    );
    assert_eq!(
        (jobs[1].sampling.dt, jobs[1].sampling.n_samples),
        (0.01, 101)
    );
    let b = &jobs[0].plant.model.state_space().unwrap().b;
    assert!((b.data[1] - 7.0 * 14.14 * 14.14).abs() < 1e-9);
    let y = jobs[0].reference.sample(0.02, 51, 1).unwrap();
    assert!((y[0][25] - (30f64.to_radians() * (std::f64::consts::PI).sin())).abs() < 1e-12);
    let distinct: HashSet<_> = jobs.iter().map(|j| j.key).collect();
    assert_eq!(distinct.len(), 12);
}

#[test]
fn the_same_point_in_two_studies_has_the_same_key() {
    let a = load(E3);
    // renamed study, plant, reference and law label; 1.0 instead of 1; keys and tables in a
    // different order; a larger grid containing the point; other output and kernel settings
    let b = load(
        r#"
[[laws]]
gains = { ld2 = 0.1, lp2 = 0.2, ld1 = 0.1, lp1 = [0.25, 0.3, 0.35] }
label = "mine"
law = "fast"

[output]
dir = "elsewhere"
record = "summary"

[[references]]
frequency = "5.0 rad/s"
kind = "sine"
name = "yd"
amplitude = 1.0

[[plants]]
D = [[1.0]]
C = [[2.0, 0.0]]
kind = "continuous"
B = [[1.0], [0.0]]
name = "another name"
A = [[-2.0, 3.0], [0.0, 1.0]]
horizon = 2
dt = 0.01

[study]
kernel = "dense"
name = "other"
description = "not the same study"
"#,
    );
    let ka = keys(&a);
    let kb = keys(&b);
    assert_eq!(ka.len(), 1);
    assert_eq!(kb.len(), 3);
    assert_eq!(kb[1], ka[0]);
    assert!(!kb.contains(&JobKey(0)));
}

#[test]
fn keys_change_with_what_changes_results() {
    let base = keys(&load(E3))[0];
    for (from, to) in [
        ("dt = 0.01", "dt = 0.005"),
        ("horizon = 2.0", "horizon = 1.0"),
        ("lp1 = 0.3", "lp1 = 0.30000000000000004"),
        ("D = [[1]]", "D = [[1.5]]"),
        ("amplitude = 1", "amplitude = 2"),
        ("frequency = \"5 rad/s\"", "frequency = \"5 Hz\""),
    ] {
        let k = keys(&load(&E3.replace(from, to)))[0];
        assert_ne!(k, base, "{from} -> {to} should change the key");
    }
    let k = keys(&load(&(E3.to_owned() + "\n[run]\nmax_trials = 7\n")))[0];
    assert_ne!(k, base);
    // x0 = 0 written out is the default
    let k = keys(&load(&E3.replace("D = [[1]]", "D = [[1]]\nx0 = [0, -0.0]")))[0];
    assert_eq!(k, base);
    // -0.0 is 0.0
    let k = keys(&load(&E3.replace("[0, 1]]", "[-0.0, 1]]")))[0];
    assert_eq!(k, base);
}

#[test]
fn shards_partition_the_plan() {
    let text = E3
        .replace("lp1 = 0.3", "lp1 = { linspace = [0, 1, 50] }")
        .replace("ld1 = 0.1", "ld1 = [0.1, 0.2, 0.3]");
    let s = load(&text);
    let all: HashSet<JobKey> = keys(&s).into_iter().collect();
    assert_eq!(all.len(), 150);
    for n in [1, 2, 3, 7, 16] {
        let mut union = HashSet::new();
        let mut total = 0;
        for i in 0..n {
            let shard = Shard::new(i, n).unwrap();
            for j in s.jobs_in(shard) {
                assert!(shard.contains(j.key));
                union.insert(j.key);
                total += 1;
            }
        }
        assert_eq!(total, 150, "n = {n}: a job is in two shards");
        assert_eq!(union, all, "n = {n}");
    }
    let sum = s
        .summary(Some(Shard::new(1, 3).unwrap()), EstimateBasis::default())
        .unwrap();
    assert_eq!(
        sum.jobs,
        s.jobs_in(Shard::new(1, 3).unwrap()).count() as u64
    );
}

#[test]
fn summary_counts_operators_by_plant_case_and_k2() {
    // K2 = lp2 - ld2: lp2 in {0, .1, .2}, ld2 in {0, .1} gives K2 in {0, .1, .2, -.1, .1(dup), 0(dup)}
    let text = E3.replace(
        "lp2 = 0.2, ld2 = 0.1",
        "lp2 = [0.0, 0.1, 0.2], ld2 = [0.0, 0.1]",
    ) + "\n[[laws]]\nlaw = \"p-type\"\ngains.lp1 = [0.3, 0.6]\n";
    let s = load(&text);
    let sum = s
        .summary(
            None,
            EstimateBasis {
                threads: 2,
                gflops_per_thread: 1.0,
            },
        )
        .unwrap();
    assert_eq!(sum.jobs, 6 + 2);
    let k2: HashSet<u64> = s.jobs().map(|j| j.gains.k2().to_bits()).collect();
    assert_eq!(sum.operators, k2.len() as u64);
    assert!(sum.operators_exact);
    assert_eq!(sum.max_trials, 8 * 50);
    // the shard walk agrees with the closed form on the whole plan
    let walked = s
        .summary(
            Some(Shard::ALL),
            EstimateBasis {
                threads: 2,
                gflops_per_thread: 1.0,
            },
        )
        .unwrap();
    assert_eq!(walked.operators, sum.operators);
    assert_eq!(walked.jobs, sum.jobs);
    assert!((walked.flops_estimate - sum.flops_estimate).abs() <= 1e-9 * sum.flops_estimate);
    assert_eq!(walked.largest_operator_bytes, 8 * 201 * 201 * 3);
}

#[test]
fn a_billion_jobs_count_without_enumeration() {
    let text = E3.replace(
        "gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }",
        "gains = { lp1 = { linspace = [0, 1, 1000] }, ld1 = { linspace = [0, 0.5, 1000] }, lp2 = { logspace = [1e-3, 1, 1000] }, ld2 = 0.1 }",
    );
    let t0 = Instant::now();
    let s = load(&text);
    let n = s.job_count().unwrap();
    let sum = s.summary(None, EstimateBasis::default()).unwrap();
    let first: Vec<_> = s.jobs().take(3).collect();
    println!(
        "loaded, counted and summarised 10^9 jobs in {:?}",
        t0.elapsed()
    );
    assert_eq!(n, 1_000_000_000);
    assert_eq!(sum.jobs, 1_000_000_000);
    assert_eq!(sum.operators, 1000);
    assert_eq!(first[2].index, 2);
    let want = 1e-3 * 1000f64.powf(2.0 / 999.0);
    assert!(
        (first[2].gains.lp2.unwrap() - want).abs() < 1e-15,
        "{:?}",
        first[2].gains
    );
}

#[test]
fn count_overflow_is_an_error_not_a_panic() {
    let text = E3.replace(
        "gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }",
        "gains = { lp1 = { linspace = [0, 1, 1000000] }, ld1 = { linspace = [0, 1, 1000000] }, lp2 = { linspace = [0, 1, 1000000] }, ld2 = { linspace = [0, 1, 1000000] } }",
    );
    match Study::from_toml(&text, Path::new("t.toml"), Path::new(".")) {
        Err(e) => assert!(e.to_string().contains("2^64"), "{e}"),
        Ok(s) => assert!(s.job_count().is_err()),
    }
}

#[test]
fn seedless_draws_do_not_depend_on_table_order() {
    let laws = [
        "[[laws]]\nlaw = \"p-type\"\ngains.lp1 = { uniform = [0, 1], n = 5 }\n",
        "[[laws]]\nlaw = \"open-loop-difference\"\ngains = { lp1 = { log-uniform = [0.01, 1], n = 3 }, ld1 = 0.1 }\n",
    ];
    let head = E3
        .replace("name = \"e3\"", "name = \"e3\"\nseed = 17")
        .replace(
            "[[laws]]\nlaw = \"fast\"\ngains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }\n",
            "",
        );
    let a: HashSet<JobKey> = keys(&load(&format!("{head}\n{}\n{}", laws[0], laws[1])))
        .into_iter()
        .collect();
    let b: HashSet<JobKey> = keys(&load(&format!("{head}\n{}\n{}", laws[1], laws[0])))
        .into_iter()
        .collect();
    assert_eq!(a.len(), 8);
    assert_eq!(a, b);
    // a different study seed draws other values
    let c: HashSet<JobKey> = keys(&load(
        &format!("{head}\n{}\n{}", laws[0], laws[1]).replace("seed = 17", "seed = 18"),
    ))
    .into_iter()
    .collect();
    assert!(a.is_disjoint(&c));
}
