//! The executor's results do not depend on thread count, batch width, chunk size or shard
//! split, and jobs that cannot run come back as results that say why.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use ilc_engine::{EngineOptions, Event, Executor};
use ilc_study::{Shard, Study};

const STUDY: &str = r#"
[study]
name = "det"
seed = 7

[sampling]
dt = 0.01
horizon = 0.5

[[plants]]
name = "e3"
kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]

[[plants]]
name = "lead1"
kind = "continuous"
A = [[0, 1], [-4, -1]]
B = [[0], [1]]
C = [[1, 0]]
D = [[0]]

[[references]]
name = "sine"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains.lp1 = { linspace = [0.1, 0.9, 4] }
gains.ld1 = [0.0, 0.1]
gains.lp2 = [0.2, -1.0]
gains.ld2 = 0.0

[[laws]]
law = "p-type"
gains.lp1 = { linspace = [0.2, 1.8, 5] }

[run]
max_trials = 12
tolerance = 1e-9
norms = [1, 2, 3.5, "inf"]
lambdas = [5]

[perturbation]
x0_sigma = 0.01
noise_sigma = 0.001
replicates = 2
"#;

fn study() -> Study {
    Study::from_toml(STUDY, Path::new("det.toml"), Path::new(".")).expect("valid study")
}

/// Every result of a run as (job index, key, a complete bit-exact rendering of the outcome).
fn run(study: &Study, options: EngineOptions, shard: Option<Shard>) -> Vec<(u64, u128, String)> {
    let exec = Executor::new(study, options).expect("executor");
    let mut rows = Vec::new();
    let jobs: Box<dyn Iterator<Item = _> + Send> = match shard {
        Some(s) => Box::new(study.jobs_in(s)),
        None => Box::new(study.jobs()),
    };
    exec.run(
        jobs,
        |_| false,
        &AtomicBool::new(false),
        |ev| {
            if let Event::JobDone(r) = ev {
                let mut o = r.outcome.clone();
                o.kernel = "";
                rows.push((r.job.index, r.job.key.0, format!("{o:?} {:?}", r.error)));
            }
            Ok::<(), ()>(())
        },
    )
    .expect("run");
    // In plan order: the jobs of a chunk run in batches grouped by operator (two plants, two
    // laws and two current-trial gains here interleave in every chunk) and come back merged.
    assert!(
        rows.windows(2).all(|w| w[0].0 < w[1].0),
        "results not in plan order: {:?}",
        rows.iter().map(|r| r.0).collect::<Vec<_>>()
    );
    rows
}

#[test]
fn identical_for_any_threads_batch_width_chunk_and_shards() {
    let study = study();
    let base = run(
        &study,
        EngineOptions {
            threads: 1,
            ..EngineOptions::default()
        },
        None,
    );
    assert_eq!(base.len() as u64, study.job_count().unwrap());
    let variants = [
        EngineOptions {
            threads: 2,
            ..EngineOptions::default()
        },
        EngineOptions {
            threads: 2,
            batch_jobs: 1,
            chunk_jobs: 3,
            ..EngineOptions::default()
        },
        EngineOptions {
            threads: 2,
            batch_jobs: 5,
            chunk_jobs: 17,
            operator_cache_bytes: 0,
            ..EngineOptions::default()
        },
    ];
    for opts in variants {
        let other = run(&study, opts.clone(), None);
        assert_eq!(other, base, "results changed with {opts:?}");
    }
    // Three shards: their union is the whole plan with identical outcomes.
    let mut union: Vec<_> = (0..3)
        .flat_map(|i| {
            run(
                &study,
                EngineOptions::default(),
                Some(Shard::new(i, 3).unwrap()),
            )
        })
        .collect();
    union.sort();
    let mut sorted = base.clone();
    sorted.sort();
    assert_eq!(union, sorted);
}

#[test]
fn mapped_results_are_made_on_the_workers_and_reported_in_plan_order() {
    let study = study();
    let options = EngineOptions {
        threads: 2,
        chunk_jobs: 7,
        batch_jobs: 3,
        ..EngineOptions::default()
    };
    let base = run(&study, options.clone(), None);
    let exec = Executor::new(&study, options).unwrap();
    let mut mapped = Vec::new();
    let stats = exec
        .run_mapped(
            study.jobs(),
            |_| false,
            &AtomicBool::new(false),
            |r| {
                let mut o = r.outcome.clone();
                o.kernel = "";
                let thread = std::thread::current().name().map(str::to_string);
                (
                    (r.job.index, r.job.key.0, format!("{o:?} {:?}", r.error)),
                    thread,
                )
            },
            |ev| {
                if let Event::JobDone(m) = ev {
                    mapped.push(m);
                }
                Ok::<(), ()>(())
            },
        )
        .unwrap();
    assert_eq!(stats.jobs as usize, base.len());
    let (rows, threads): (Vec<_>, Vec<_>) = mapped.into_iter().unzip();
    // The same results as `run`, in the same (plan) order.
    assert_eq!(rows, base);
    // Every job of this study runs (ill-posed ones fail in the operator build, on a worker).
    for t in &threads {
        assert!(
            t.as_deref().is_some_and(|n| n.starts_with("ilc-worker-")),
            "mapped on {t:?}"
        );
    }
}

#[test]
fn ill_posed_jobs_are_rows_not_panics() {
    let study = study();
    let exec = Executor::new(&study, EngineOptions::default()).unwrap();
    let mut ill = 0;
    let mut ran = 0;
    exec.run(
        study.jobs(),
        |_| false,
        &AtomicBool::new(false),
        |ev| {
            if let Event::JobDone(r) = ev {
                // lp2 = -1, ld2 = 0 on the D = 1 plant: I + D K2 = 0, a singular algebraic loop.
                let singular = r.job.gains.lp2 == Some(-1.0) && r.job.plant.name.as_ref() == "e3";
                if singular {
                    assert_eq!(r.outcome.termination.code(), "ill_posed", "{:?}", r.error);
                    assert_eq!(r.outcome.trials_run, 0);
                    assert!(r.error.as_deref().unwrap().contains("singular"));
                    ill += 1;
                } else {
                    assert!(r.error.is_none(), "{:?}", r.error);
                    assert!(r.outcome.trials_run >= 1);
                    ran += 1;
                }
            }
            Ok::<(), ()>(())
        },
    )
    .unwrap();
    // 4 lp1 x 2 ld1 x 1 lp2 (= -1) x 2 replicates on plant e3.
    assert_eq!(ill, 16);
    assert!(ran > 0);
}

#[test]
fn skips_done_jobs_and_stops_on_request() {
    let study = study();
    let exec = Executor::new(
        &study,
        EngineOptions {
            chunk_jobs: 4,
            ..EngineOptions::default()
        },
    )
    .unwrap();
    let total = study.job_count().unwrap();
    let stats = exec
        .run(
            study.jobs(),
            |j| j.index % 2 == 0,
            &AtomicBool::new(false),
            |_| Ok::<(), ()>(()),
        )
        .unwrap();
    assert_eq!(stats.jobs + stats.skipped, total);
    assert_eq!(stats.skipped, total.div_ceil(2));
    // A raised stop flag: nothing new is taken.
    let stats = exec
        .run(
            study.jobs(),
            |_| false,
            &AtomicBool::new(true),
            |_| Ok::<(), ()>(()),
        )
        .unwrap();
    assert!(stats.stopped);
    assert_eq!(stats.jobs, 0);
}

/// [`Executor::chunks`] is the cut a run makes: its chunk sizes are those of the run's
/// `ChunkDone` events; the first three chunks hold 1/8, 1/4 and 1/2 of `chunk_jobs`, the rest
/// `chunk_jobs` (the last the remainder); skipped jobs are counted and take no room; and a work
/// budget below one job's estimate cuts a chunk after every job.
#[test]
fn chunks_are_the_runs_cut_by_jobs_ramp_and_work() {
    let study = study();
    let total = study.job_count().unwrap() as usize;
    let sizes_of = |options: EngineOptions, skip: bool| {
        let exec = Executor::new(&study, options).unwrap();
        let done = move |j: &ilc_study::Job| skip && j.index % 2 == 0;
        let mut chunks = exec.chunks(study.jobs(), done);
        let cut: Vec<usize> = chunks.by_ref().map(|c| c.len()).collect();
        let skipped = chunks.skipped as usize;
        let mut ran = Vec::new();
        exec.run(study.jobs(), done, &AtomicBool::new(false), |ev| {
            if let Event::ChunkDone { jobs, .. } = ev {
                ran.push(jobs);
            }
            Ok::<(), ()>(())
        })
        .unwrap();
        assert_eq!(cut, ran, "the run's chunks");
        (cut, skipped)
    };
    let by_jobs = EngineOptions {
        chunk_jobs: 16,
        chunk_work: 1e30,
        ..EngineOptions::default()
    };
    let expected = |n: usize| {
        let mut sizes = Vec::new();
        let mut left = n;
        for cap in [2, 4, 8].into_iter().chain(std::iter::repeat(16)) {
            if left == 0 {
                break;
            }
            sizes.push(cap.min(left));
            left -= cap.min(left);
        }
        sizes
    };
    assert_eq!(sizes_of(by_jobs.clone(), false), (expected(total), 0));
    let kept = total / 2;
    assert_eq!(sizes_of(by_jobs, true), (expected(kept), total - kept));
    let by_work = EngineOptions {
        chunk_work: 1e-9,
        ..EngineOptions::default()
    };
    assert_eq!(sizes_of(by_work, false), (vec![1; total], 0));
}
