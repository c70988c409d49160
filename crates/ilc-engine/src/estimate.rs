//! What a job costs, from the cost model: the kernel the engine will run it on
//! ([`ilc_core::KernelCost`]), the runner's path (SIMD lanes for deterministic jobs on the
//! state-space kernel, job by job otherwise) and the rows it writes. The executor sizes its
//! chunks with [`job_work`]; `ilc-sweep plan` sums it over a plan ([`plan_estimate`]).
//!
//! The constants are measured on the development machine (2 cores, benches/README.md,
//! "Estimates"): bench-e3 (also with noise, an initial-state error, or the dense or FFT kernel
//! forced), theorem-map, theorem-verification, quickstart and benches/memory_1m.sh's million
//! summary-only jobs come out within about 35% (most within 20%) of their measured run times
//! there. They are estimates for planning; no result depends on them.

use std::sync::Arc;

use ilc_core::kernel::state_space_flops;
use ilc_core::KernelCost;
use ilc_study::{
    CountOverflow, Job, Kernel, OutputSettings, Perturbation, PlantPoint, Record, RunSettings,
    Sampling, Shard, Study,
};

/// Per-job cost besides the trials, ns of one thread: planning the job, its bounds and spectral
/// radius, its inputs, its result row and the `jobs` row's share of the Parquet encoding.
pub const JOB_OVERHEAD_NS: f64 = 20_000.0;
/// Throughput of the state-space lane path's fused trial pass (flops per ns, one thread), for
/// the recursion's flop count ([`state_space_flops`]).
pub const LANE_FLOPS_PER_NS: f64 = 25.0;
/// The lane path's per-trial bookkeeping of one job (norms, stop rules, ratio checks), ns.
pub const LANE_TRIAL_NS: f64 = 70.0;
/// The job-by-job path's bookkeeping per output sample and trial (learning input, next input,
/// norms), ns.
pub const BOOKKEEPING_NS_PER_SAMPLE: f64 = 2.0;
/// A perturbed job's measurement noise, per output sample and trial (the normal draws and
/// the reference term redrawn with them), ns.
pub const NOISE_NS_PER_SAMPLE: f64 = 22.0;
/// A perturbed job's initial-state error, per output sample, state and trial (the free
/// response O x0 of the trial's x0 draw), ns.
pub const X0_NS_PER_SAMPLE_STATE: f64 = 1.2;
/// One `curves` row (a trial's error norms), encoded and written, ns.
pub const CURVE_ROW_NS: f64 = 100.0;
/// One `signals` row (a sample of a recorded trial), encoded and written, ns.
pub const SIGNAL_ROW_NS: f64 = 150.0;
/// Building one operator (plant point x K2: discretisation, Markov parameters, the bounds'
/// data), ns: this much plus [`OPERATOR_NS_PER_SAMPLE`] per sample and input-output pair.
pub const OPERATOR_NS: f64 = 6_000.0;
/// See [`OPERATOR_NS`].
pub const OPERATOR_NS_PER_SAMPLE: f64 = 250.0;
/// The Markov blocks of T and S by block forward substitution: ns per multiply-add of the
/// O(N^2) sums (criterion `operator_build/markov-t-s-blocks`: 0.32 ms, 4.9 ms and 77 ms at
/// N = 1000, 4000, 16000 for SISO, about 0.3 ns per term).
pub const BLOCKS_NS_PER_TERM: f64 = 0.3;
/// A run's fixed cost (process start, the results folder's lock, manifest and fsyncs), ns.
pub const STARTUP_NS: f64 = 15e6;

/// Estimated work of one job in nanoseconds of one thread, every trial running (an upper
/// estimate for jobs that stop early). Used to size the executor's chunks; it changes no
/// result.
pub fn job_work(job: &Job, kernel: Kernel, output: &OutputSettings) -> f64 {
    case_work(
        &job.plant,
        job.sampling,
        &job.run,
        &job.perturbation,
        kernel,
        output,
    )
    .0
}

/// [`case_work`] of jobs in plan order, remembering the last job's case: a job's estimate depends
/// only on its plant point, sampling, run and perturbation settings, and the plan lists the jobs
/// of one plant case together, so nearly every call is a comparison. (The remembered `Arc`s keep
/// what they point to alive, so no other value can reuse those addresses.)
pub(crate) struct CaseWork<'a> {
    kernel: Kernel,
    output: &'a OutputSettings,
    last: Option<LastCase>,
}

/// The case [`CaseWork`] saw last, and its estimate.
struct LastCase {
    plant: Arc<PlantPoint>,
    sampling: Sampling,
    run: Arc<RunSettings>,
    perturbation: Arc<Perturbation>,
    work: (f64, ilc_core::Kernel),
}

impl<'a> CaseWork<'a> {
    /// Estimates for a study forcing `kernel` (or not) and writing `output`.
    pub(crate) fn new(kernel: Kernel, output: &'a OutputSettings) -> Self {
        Self {
            kernel,
            output,
            last: None,
        }
    }

    /// `job`'s kernel and estimated work in ns, as [`case_work`] gives them.
    pub(crate) fn of(&mut self, job: &Job) -> (f64, ilc_core::Kernel) {
        if let Some(c) = &self.last {
            if Arc::ptr_eq(&c.plant, &job.plant)
                && c.sampling == job.sampling
                && Arc::ptr_eq(&c.run, &job.run)
                && Arc::ptr_eq(&c.perturbation, &job.perturbation)
            {
                return c.work;
            }
        }
        let work = case_work(
            &job.plant,
            job.sampling,
            &job.run,
            &job.perturbation,
            self.kernel,
            self.output,
        );
        self.last = Some(LastCase {
            plant: Arc::clone(&job.plant),
            sampling: job.sampling,
            run: Arc::clone(&job.run),
            perturbation: Arc::clone(&job.perturbation),
            work,
        });
        work
    }
}

/// The kernel the engine runs a job of this plant and sampling on, and the job's estimated work
/// in ns (see [`job_work`]).
fn case_work(
    plant: &PlantPoint,
    sampling: Sampling,
    run: &RunSettings,
    perturbation: &Perturbation,
    kernel: Kernel,
    output: &OutputSettings,
) -> (f64, ilc_core::Kernel) {
    let n = sampling.n_samples;
    let (m, r) = (plant.model.outputs(), plant.model.inputs());
    // As the kernel: the states inputs reach and outputs see (same pattern as after the ZOH);
    // none for a plant given by Markov parameters, which has no state-space kernel.
    let states = plant.model.state_space().map(|ss| {
        ilc_core::structural_states(
            ss.states(),
            r,
            m,
            |i, j| ss.a.get(i, j),
            |i, j| ss.b.get(i, j),
            |i, j| ss.c.get(i, j),
        )
        .len()
    });
    let cost = KernelCost::estimate(n, states, m, r);
    let chosen = crate::executor::choose(kernel, &cost);
    let per_trial = match chosen {
        ilc_core::Kernel::StateSpace if !perturbation.is_active() => {
            // The lane path: one fused pass per trial, the recursion's flops at the lane
            // pass's rate.
            state_space_flops(n, states.unwrap_or(0), m, r) / LANE_FLOPS_PER_NS + LANE_TRIAL_NS
        }
        k => {
            let kernel_ns = match k {
                ilc_core::Kernel::DenseLifted => cost.dense,
                ilc_core::Kernel::StateSpace => cost.state_space.unwrap_or(cost.dense),
                ilc_core::Kernel::Fft => cost.fft,
            };
            // A dense kernel beyond its memory limit is never run: price it as the FFT.
            let kernel_ns = if kernel_ns.is_finite() {
                kernel_ns
            } else {
                cost.fft
            };
            // Perturbed jobs redraw their noise and initial state every trial.
            let noise = if perturbation.noise_sigma > 0.0 {
                NOISE_NS_PER_SAMPLE * (n * m) as f64
            } else {
                0.0
            };
            let x0 = if perturbation.x0_sigma > 0.0 {
                X0_NS_PER_SAMPLE_STATE * (n * m * plant.model.states()) as f64
            } else {
                0.0
            };
            kernel_ns + BOOKKEEPING_NS_PER_SAMPLE * (n * m) as f64 + noise + x0
        }
    };
    let trials = f64::from(run.max_trials);
    let rows = match output.record {
        Record::Summary => 0.0,
        Record::Curves => trials * CURVE_ROW_NS,
        Record::Signals => {
            // Validation keeps the trials distinct and within 1..=max_trials.
            let recorded = output.signal_trials.len();
            trials * CURVE_ROW_NS + (recorded * n) as f64 * SIGNAL_ROW_NS
        }
    };
    (trials * per_trial + rows + JOB_OVERHEAD_NS, chosen)
}

/// Building one operator of this plant and sampling for `kernel`, ns (see [`OPERATOR_NS`]);
/// the dense and FFT kernels also need the Markov blocks of T and S ([`BLOCKS_NS_PER_TERM`]).
fn operator_work(plant: &PlantPoint, sampling: Sampling, kernel: ilc_core::Kernel) -> f64 {
    let (m, r) = (plant.model.outputs() as f64, plant.model.inputs() as f64);
    let n = sampling.n_samples as f64;
    let blocks = match kernel {
        ilc_core::Kernel::StateSpace => 0.0,
        // sum_{j < N} j terms of m x m times m x (r + m) (an upper estimate: with K2 = 0 the
        // substitution is skipped).
        ilc_core::Kernel::DenseLifted | ilc_core::Kernel::Fft => {
            BLOCKS_NS_PER_TERM * n * n / 2.0 * m * m * (r + m)
        }
    };
    OPERATOR_NS + OPERATOR_NS_PER_SAMPLE * n * m * r + blocks
}

/// Memory of one plant case on `kernel`, bytes: the operator as the engine builds it for that
/// kernel (what [`ilc_core::Operator::heap_bytes`] and the operator cache count) and the
/// kernel instance's own buffers, one per worker thread.
///
/// Every operator holds the Markov blocks (N m r) and the free response (N m n). The dense
/// kernel adds G (N m x N r), [T | -S] (N m x N (r + m)) and the Markov blocks of T and S;
/// the FFT kernel only the blocks of T and S, and per thread the lags of G, T and S and their
/// tail spectra (about 4 N complex values per channel pair over the block lengths it uses), and
/// per input channel a column's block spectra (2 N complex values), magnitudes and suffix maxima.
/// The state-space kernel adds nothing that grows with N beyond a lane block.
fn case_memory(plant: &PlantPoint, sampling: Sampling, kernel: ilc_core::Kernel) -> (f64, f64) {
    let n = sampling.n_samples as f64;
    let (m, r) = (plant.model.outputs() as f64, plant.model.inputs() as f64);
    let states = plant.model.states() as f64;
    let base = n * m * r + n * m * states;
    let blocks = n * m * (r + m);
    let pairs = m * r + m * r + m * m;
    let (op, kernel_bytes) = match kernel {
        ilc_core::Kernel::DenseLifted => (
            base + n * n * m * r + n * n * m * (r + m) + blocks,
            8.0 * ilc_core::kernel::DENSE_BLOCK as f64 * n * (r + m),
        ),
        ilc_core::Kernel::StateSpace => (base, 0.0),
        ilc_core::Kernel::Fft => (
            base + blocks,
            8.0 * n * pairs + 64.0 * n * pairs + 48.0 * n * (r + m),
        ),
    };
    (8.0 * op, kernel_bytes)
}

/// A plan's estimated work: what `ilc-sweep plan` prints as the expected run time.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanEstimate {
    /// Nanoseconds of one thread over all jobs and operators, every job running all its
    /// trials (the run's fixed [`STARTUP_NS`] not included).
    pub work_ns: f64,
    /// Jobs per kernel the engine will run them on (kernels without jobs left out), in
    /// [`ilc_core::Kernel`] order: dense, state space, FFT.
    pub jobs_by_kernel: Vec<(ilc_core::Kernel, f64)>,
    /// Bytes of the largest operator as built for the kernel its plant case runs on (the
    /// dense kernel's N x N matrices only where it is the one picked).
    pub largest_operator_bytes: f64,
    /// Bytes of every distinct operator together, each as built for its kernel.
    pub all_operators_bytes: f64,
    /// Bytes of the largest kernel instance's own buffers (one per worker thread).
    pub largest_kernel_bytes: f64,
}

impl PlanEstimate {
    /// Wall seconds on `threads` worker threads: the fixed start-up plus the work spread
    /// evenly.
    pub fn seconds(&self, threads: usize) -> f64 {
        (STARTUP_NS + self.work_ns / threads.max(1) as f64) / 1e9
    }

    /// Peak bytes if each of `threads` workers holds the largest operator, its kernel's
    /// buffers and one job workspace of `job_workspace_bytes`.
    pub fn memory_bytes(&self, threads: usize, job_workspace_bytes: f64) -> f64 {
        threads.max(1) as f64
            * (self.largest_operator_bytes + self.largest_kernel_bytes + job_workspace_bytes)
    }
}

/// The estimated work of a whole plan (`shard = None`: closed form over the plant cases, as
/// [`Study::summary`]; a 10^9-job plan takes microseconds) or of one shard (walks its jobs).
pub fn plan_estimate(study: &Study, shard: Option<Shard>) -> Result<PlanEstimate, CountOverflow> {
    let kinds = [
        ilc_core::Kernel::DenseLifted,
        ilc_core::Kernel::StateSpace,
        ilc_core::Kernel::Fft,
    ];
    let mut jobs = [0.0_f64; 3];
    let (mut work_ns, mut operator_ns) = (0.0, 0.0);
    let (mut largest_op, mut all_ops, mut largest_kernel) = (0.0_f64, 0.0_f64, 0.0_f64);
    let mut add = |(ns, k): (f64, ilc_core::Kernel), count: f64| {
        work_ns += ns * count;
        if let Some(i) = kinds.iter().position(|&x| x == k) {
            jobs[i] += count;
        }
    };
    match shard {
        None => {
            let gain_points = study.law_points().ok_or(CountOverflow {
                what: "gain points".into(),
            })?;
            // Every plant case holds the same jobs: references x gain points x replicates,
            // and the same operators, one per distinct K2.
            let per_case = study.references.len() as f64
                * gain_points as f64
                * f64::from(study.perturbation.replicates);
            let operators = study.distinct_k2().0 as f64;
            for (pi, p) in study.plants.iter().enumerate() {
                let family = p.family_len().unwrap_or(0) as f64;
                // The cost depends on the shapes (n, m, r, N) only, the same at every family point.
                let point = p.point(pi, 0);
                for s in 0..p.sampling_len().unwrap_or(0) {
                    let w = case_work(
                        &point,
                        p.sampling(s),
                        &study.run,
                        &study.perturbation,
                        study.kernel,
                        &study.output,
                    );
                    let (op_bytes, kernel_bytes) = case_memory(&point, p.sampling(s), w.1);
                    largest_op = largest_op.max(op_bytes);
                    largest_kernel = largest_kernel.max(kernel_bytes);
                    all_ops += family * operators * op_bytes;
                    add(w, family * per_case);
                    operator_ns += family * operators * operator_work(&point, p.sampling(s), w.1);
                }
            }
        }
        Some(sh) => {
            // Distinct operators: (plant, family point, N, dt, K2), as Study::summary counts them.
            let mut operators = std::collections::HashSet::new();
            let mut case = CaseWork::new(study.kernel, &study.output);
            for job in study.jobs_in(sh) {
                let op = (
                    job.plant.plant_index,
                    job.plant.point_index,
                    job.sampling.n_samples,
                    job.sampling.dt.to_bits(),
                    job.gains.k2().to_bits(),
                );
                let w = case.of(&job);
                if operators.insert(op) {
                    operator_ns += operator_work(&job.plant, job.sampling, w.1);
                    let (op_bytes, kernel_bytes) = case_memory(&job.plant, job.sampling, w.1);
                    largest_op = largest_op.max(op_bytes);
                    largest_kernel = largest_kernel.max(kernel_bytes);
                    all_ops += op_bytes;
                }
                add(w, 1.0);
            }
        }
    }
    Ok(PlanEstimate {
        work_ns: work_ns + operator_ns,
        jobs_by_kernel: kinds
            .into_iter()
            .zip(jobs)
            .filter(|&(_, n)| n > 0.0)
            .collect(),
        largest_operator_bytes: largest_op,
        all_operators_bytes: all_ops,
        largest_kernel_bytes: largest_kernel,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 100-job E3 study (times the `lp2` values); `header` goes into [study], `extra` after
    /// the laws.
    fn study_with(header: &str, lp2: &str, extra: &str) -> Study {
        let text = format!(
            r#"
[study]
name = "estimate"
{header}
[sampling]
dt = 0.01
horizon = 2.0
[[plants]]
name = "e3"
kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]
[[references]]
name = "sin"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"
[[laws]]
law = "fast"
gains.lp1 = {{ linspace = [0.0, 0.6, 10] }}
gains.ld1 = {{ linspace = [0.0, 0.2, 10] }}
gains.lp2 = {lp2}
gains.ld2 = 0.1
{extra}
"#
        );
        let file = std::path::Path::new("estimate.toml");
        Study::from_toml(&text, file, std::path::Path::new(".")).expect("valid study")
    }

    fn study(header: &str, extra: &str) -> Study {
        study_with(header, "0.2", extra)
    }

    #[test]
    fn the_closed_form_equals_the_sum_over_every_job_and_operator() {
        for (header, lp2, extra) in [
            (
                "",
                "0.2",
                "[run]\nmax_trials = 7\n[output]\nrecord = \"curves\"",
            ),
            ("kernel = \"dense\"", "0.2", "[run]\nmax_trials = 3"),
            (
                "",
                "{ linspace = [0.1, 0.3, 4] }",
                "[output]\nrecord = \"signals\"\nsignal_trials = [1, 2, 50]",
            ),
        ] {
            let s = study_with(header, lp2, extra);
            let whole = plan_estimate(&s, None).unwrap();
            let walked = plan_estimate(&s, Some(Shard::ALL)).unwrap();
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b;
            assert!(close(whole.work_ns, walked.work_ns), "{lp2} {extra}");
            assert_eq!(whole.jobs_by_kernel, walked.jobs_by_kernel, "{extra}");
            let jobs: Vec<Job> = s.jobs().collect();
            let by_job: f64 = jobs.iter().map(|j| job_work(j, s.kernel, &s.output)).sum();
            // One operator per distinct K2 = Lp2 + Ld2 (the plant and sampling are fixed).
            let operators = s.summary(None, Default::default()).unwrap().operators;
            assert_eq!(operators, if lp2 == "0.2" { 1 } else { 4 });
            let expected = by_job
                + operators as f64
                    * operator_work(&jobs[0].plant, jobs[0].sampling, whole.jobs_by_kernel[0].0);
            assert!(
                close(whole.work_ns, expected),
                "{extra}: {} vs {expected}",
                whole.work_ns
            );
            let counted: f64 = whole.jobs_by_kernel.iter().map(|(_, n)| n).sum();
            assert_eq!(counted, jobs.len() as f64, "{extra}");
        }
    }

    /// The remembered case gives what `case_work` gives, whatever order the jobs come in (plan
    /// order, reversed, or alternating between two plants).
    #[test]
    fn case_work_remembers_only_the_same_case() {
        let second = "[[plants]]\nname = \"slow\"\nkind = \"continuous\"\nA = [[-1, 0], [0, -3]]\n\
                      B = [[1], [1]]\nC = [[1, 1]]\nD = [[0.5]]\n[run]\nmax_trials = 9";
        let s = study("", second);
        let jobs: Vec<Job> = s.jobs().collect();
        let (a, b) = jobs.split_at(jobs.len() / 2);
        assert!(!Arc::ptr_eq(&a[0].plant, &b[0].plant), "two plant cases");
        let alternating: Vec<&Job> = a.iter().zip(b).flat_map(|(x, y)| [x, y]).collect();
        for order in [
            jobs.iter().collect::<Vec<_>>(),
            jobs.iter().rev().collect(),
            alternating,
        ] {
            let mut case = CaseWork::new(s.kernel, &s.output);
            for j in order {
                let direct = case_work(
                    &j.plant,
                    j.sampling,
                    &j.run,
                    &j.perturbation,
                    s.kernel,
                    &s.output,
                );
                let remembered = case.of(j);
                assert_eq!(
                    remembered.0.to_bits(),
                    direct.0.to_bits(),
                    "job {}",
                    j.index
                );
                assert_eq!(remembered.1, direct.1, "job {}", j.index);
            }
        }
        // The plants differ in cost, so a stale estimate would have been caught.
        let w = |j: &Job| job_work(j, s.kernel, &s.output);
        assert_ne!(w(&a[0]).to_bits(), w(&b[0]).to_bits());
    }

    #[test]
    fn the_kernel_and_the_recorded_rows_are_priced() {
        let lanes = plan_estimate(&study("", "[output]\nrecord = \"summary\""), None).unwrap();
        assert_eq!(
            lanes.jobs_by_kernel,
            vec![(ilc_core::Kernel::StateSpace, 100.0)]
        );
        let curves = plan_estimate(&study("", "[output]\nrecord = \"curves\""), None).unwrap();
        // 100 jobs x 50 trials x one curve row each.
        let rows = curves.work_ns - lanes.work_ns;
        assert!((rows - 100.0 * 50.0 * CURVE_ROW_NS).abs() < 1e-6, "{rows}");
        let dense = plan_estimate(&study("kernel = \"dense\"", ""), None).unwrap();
        assert_eq!(
            dense.jobs_by_kernel,
            vec![(ilc_core::Kernel::DenseLifted, 100.0)]
        );
        // N = 201: the dense lifted product (2 N^2 flops per trial) costs more than the lanes.
        assert!(dense.work_ns > lanes.work_ns);
        let noisy = plan_estimate(
            &study("", "[perturbation]\nnoise_sigma = 0.01\nseed = 3"),
            None,
        )
        .unwrap();
        // Perturbed jobs run job by job on the same kernel: dearer than the lane path.
        assert_eq!(
            noisy.jobs_by_kernel,
            vec![(ilc_core::Kernel::StateSpace, 100.0)]
        );
        assert!(noisy.work_ns > lanes.work_ns);
        // Noise and an initial-state error are priced per trial: 100 jobs x 50 trials x
        // (noise per output sample - x0 per output sample and state), N = 201, n = 2.
        let x0 = plan_estimate(
            &study("", "[perturbation]\nx0_sigma = 0.01\nseed = 3"),
            None,
        )
        .unwrap();
        let per_trial = 201.0 * NOISE_NS_PER_SAMPLE - 201.0 * 2.0 * X0_NS_PER_SAMPLE_STATE;
        let diff = noisy.work_ns - x0.work_ns;
        assert!(
            (diff - 100.0 * 50.0 * per_trial).abs() < 1e-6 * diff.abs(),
            "{diff}"
        );
        // Start-up is paid once; the work is shared by the threads.
        let work_s = lanes.seconds(1) - lanes.seconds(2);
        assert!((work_s - lanes.work_ns / 2e9).abs() < 1e-15);
    }

    /// The operator bytes `plan` prints are what the operators the executor builds for each
    /// kernel hold once that kernel has run a trial on them (what the operator cache counts),
    /// for a state-space plant and for a plant given by Markov parameters.
    #[test]
    fn operator_memory_is_what_the_built_operators_hold() {
        use crate::convert;
        use ilc_core::{run_batch_with_kernel, JobInput, RunSettings as CoreRun};
        let markov = "[[plants]]\nname = \"h\"\nkind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5, 0.25, 0.125, 0.0625]\nsamples = 5";
        for (kernel, plant) in [
            ("auto", ""),
            ("dense", ""),
            ("fft", ""),
            ("dense", markov),
            ("fft", markov),
        ] {
            let mut s = study(&format!("kernel = \"{kernel}\""), plant);
            if !plant.is_empty() {
                s.plants.remove(0);
            }
            let est = plan_estimate(&s, None).unwrap();
            let job = s.jobs().next().unwrap();
            let (m, r) = (job.plant.model.outputs(), job.plant.model.inputs());
            let law = convert::normalised_law(&job, m, r).unwrap();
            let core = convert::core_plant(&job).unwrap();
            let chosen = est.jobs_by_kernel[0].0;
            let op = core
                .operator(
                    job.sampling.n_samples,
                    convert::lead(&job),
                    &law.k2,
                    chosen.needs_dense(),
                )
                .unwrap();
            let yd = faer::Mat::<f64>::zeros(job.sampling.n_samples, m);
            let settings = CoreRun {
                max_trials: 2,
                ..CoreRun::default()
            };
            let input = JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &law,
                settings: &settings,
                seed: 1,
            };
            let mut k = chosen.instantiate(&op);
            run_batch_with_kernel(&op, &[input], k.as_mut(), faer::Par::Seq);
            assert_eq!(
                est.largest_operator_bytes,
                op.heap_bytes() as f64,
                "{kernel} {plant}: {chosen:?}"
            );
            assert_eq!(est.all_operators_bytes, op.heap_bytes() as f64);
            assert_eq!(op.dense_built(), chosen.needs_dense());
        }
    }
}
