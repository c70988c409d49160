//! The executor: pulls jobs from the planner's lazy stream in bounded chunks, groups the jobs
//! of a chunk that share an operator into batches, runs the batches on a rayon pool (one
//! level of parallelism: sequential `Par::Seq` GEMMs inside a batch), and hands the results
//! to the caller's event handler in plan order through a bounded channel.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;
use std::time::Instant;

use faer::{Mat, Par};
use ilc_core::{
    run_batch_with_kernel, JobInput, JobOutcome, KernelCost, NormalisedLaw, RunSettings,
    Termination,
};
use ilc_study::{Job, Kernel, Record, Reference, Study};
use rayon::prelude::*;

use crate::cache::{OperatorCache, OperatorKey};
use crate::convert::{self, ConvertError};
use crate::estimate::CaseWork;

/// Options of a run (none of them changes any number in the results).
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// Worker threads (0: all cores).
    pub threads: usize,
    /// Largest number of jobs advanced together (columns of one GEMM).
    pub batch_jobs: usize,
    /// Jobs pulled from the plan per chunk (bounds memory and the latency of a stop request).
    pub chunk_jobs: usize,
    /// Memory cap of the operator cache in bytes.
    pub operator_cache_bytes: usize,
    /// A chunk also ends once its estimated work (nanoseconds on the kernel the cost model
    /// picks, see [`crate::estimate::job_work`]) reaches this times the thread count, so results (and commits,
    /// and a stop request) arrive several times a second even when jobs are long, and short
    /// jobs still come in chunks big enough to keep every thread busy. Chunking changes no result.
    pub chunk_work: f64,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            threads: 0,
            batch_jobs: 64,
            chunk_jobs: 4096,
            operator_cache_bytes: 512 << 20,
            chunk_work: 2.5e8,
        }
    }
}

/// Why the executor could not run at all.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The thread pool could not be created.
    #[error("cannot start {threads} worker threads: {message}")]
    ThreadPool {
        /// Requested threads.
        threads: usize,
        /// The reason.
        message: String,
    },
    /// The study forces a kernel this build does not provide.
    #[error(
        "study sets kernel = \"{0}\", which this build does not provide; use \"auto\" or \"dense\""
    )]
    KernelUnavailable(&'static str),
}

/// One finished job: the planned job and what ilc-core found.
#[derive(Debug, Clone)]
pub struct JobResult {
    /// The planned job.
    pub job: Job,
    /// The outcome (for a job that could not run: a rejected outcome with the reason).
    pub outcome: JobOutcome,
    /// Why the job could not run, in words (`None` when it ran).
    pub error: Option<String>,
    /// This job's share of its batch's wall time, in microseconds.
    pub wall_us: u64,
}

/// What the executor reports while it runs; the progress display and the results sink both
/// consume these. `R` is what a finished job is reported as: its [`JobResult`] for
/// [`Executor::run`], the mapped value for [`Executor::run_mapped`].
#[derive(Debug)]
pub enum Event<R = Box<JobResult>> {
    /// A job finished (in plan order within its chunk; chunks in plan order).
    JobDone(R),
    /// A chunk of jobs finished; every job of it has been reported.
    ChunkDone {
        /// Jobs in the chunk.
        jobs: usize,
        /// Batches the chunk ran.
        batches: usize,
    },
}

/// Totals of a run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunStats {
    /// Jobs run and reported.
    pub jobs: u64,
    /// Jobs skipped because the caller said they were done.
    pub skipped: u64,
    /// Operators built (cache misses).
    pub operators_built: u64,
    /// True when the run stopped early because the stop flag was raised.
    pub stopped: bool,
}

/// The executor of one study.
pub struct Executor<'s> {
    study: &'s Study,
    options: EngineOptions,
    pool: rayon::ThreadPool,
    cache: OperatorCache,
}

struct Prepared {
    job: Job,
    law: Result<NormalisedLaw, ConvertError>,
    key: Option<OperatorKey>,
}

/// The inputs the jobs of one batch share: sampled references (by reference) and converted
/// settings and initial inputs (by run and perturbation block). Equal blocks give equal
/// values, so sharing changes no number.
#[derive(Default)]
struct SharedInputs {
    references: Vec<SharedReference>,
    settings: Vec<SharedSettings>,
}

/// One reference of a batch and its samples (N x m).
struct SharedReference {
    reference: Arc<Reference>,
    samples: Result<Mat<f64>, ConvertError>,
}

/// One (run, perturbation) block of a batch: the initial input and the ilc-core settings.
struct SharedSettings {
    run: Arc<ilc_study::RunSettings>,
    perturbation: Arc<ilc_study::Perturbation>,
    initial_input: Result<Option<Mat<f64>>, ConvertError>,
    settings: RunSettings,
}

/// The same block: one allocation, or equal values.
fn same<T: PartialEq>(a: &Arc<T>, b: &Arc<T>) -> bool {
    Arc::ptr_eq(a, b) || a == b
}

impl SharedInputs {
    /// Indices of `job`'s reference and settings, converting them on first sight.
    fn index(&mut self, job: &Job, study: &Study, m: usize, r: usize) -> (usize, usize) {
        let ri = match self
            .references
            .iter()
            .position(|sr| same(&sr.reference, &job.reference))
        {
            Some(i) => i,
            None => {
                self.references.push(SharedReference {
                    reference: job.reference.clone(),
                    samples: convert::reference(job, m),
                });
                self.references.len() - 1
            }
        };
        let si = match self
            .settings
            .iter()
            .position(|ss| same(&ss.run, &job.run) && same(&ss.perturbation, &job.perturbation))
        {
            Some(i) => i,
            None => {
                self.settings.push(SharedSettings {
                    run: job.run.clone(),
                    perturbation: job.perturbation.clone(),
                    initial_input: convert::initial_input(job, r),
                    settings: convert::run_settings(
                        job,
                        study.output.record,
                        &study.output.signal_trials,
                    ),
                });
                self.settings.len() - 1
            }
        };
        (ri, si)
    }
}

impl<'s> Executor<'s> {
    /// An executor for `study` (the jobs run later may be any subset of its plan).
    pub fn new(study: &'s Study, options: EngineOptions) -> Result<Self, EngineError> {
        let threads = if options.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            options.threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("ilc-worker-{i}"))
            .build()
            .map_err(|e| EngineError::ThreadPool {
                threads,
                message: e.to_string(),
            })?;
        Ok(Self {
            study,
            cache: OperatorCache::new(options.operator_cache_bytes),
            options: EngineOptions {
                threads,
                batch_jobs: options.batch_jobs.max(1),
                chunk_jobs: options.chunk_jobs.max(1),
                ..options
            },
            pool,
        })
    }

    /// Worker threads in use.
    pub fn threads(&self) -> usize {
        self.options.threads
    }

    /// The chunks a run of `jobs` (skipping those `done` says are done) takes from the plan, in
    /// order: results, events and so commits arrive chunk by chunk, and a stop request takes
    /// effect at the next chunk. A chunk holds at most [`EngineOptions::chunk_jobs`] jobs and
    /// ends once its estimated work reaches [`EngineOptions::chunk_work`] times the thread
    /// count; the first three are smaller (1/8, 1/4, 1/2 of both) so the workers start early.
    /// The cut depends only on the plan and the options, never on timing.
    pub fn chunks<I, D>(&self, jobs: I, done: D) -> Chunks<'s, I, D>
    where
        I: Iterator<Item = Job>,
        D: Fn(&Job) -> bool,
    {
        Chunks {
            jobs,
            done,
            case: CaseWork::new(self.study.kernel, &self.study.output),
            chunk_jobs: self.options.chunk_jobs,
            budget: self.options.chunk_work * self.options.threads.max(1) as f64,
            ramp: 8.0,
            skipped: 0,
        }
    }

    /// Runs `jobs` (skipping those `done` says are done) and calls `on_event` for every
    /// result, in plan order. Stops taking new chunks when `stop` is raised; the chunk in
    /// flight is finished and reported. An error from `on_event` stops the run and is
    /// returned.
    pub fn run<I, F, E>(
        &self,
        jobs: I,
        done: impl Fn(&Job) -> bool + Send,
        stop: &AtomicBool,
        on_event: F,
    ) -> Result<RunStats, E>
    where
        I: Iterator<Item = Job> + Send,
        F: FnMut(Event) -> Result<(), E>,
    {
        self.run_mapped(jobs, done, stop, Box::new, on_event)
    }

    /// [`Executor::run`], with every result passed through `map` before it is reported, on the
    /// worker thread that ran the job (a job rejected before it could run, on the thread that
    /// runs the chunks): what the caller makes of a result (a results row, say) is then made in
    /// parallel, and what the result holds is freed by the thread that allocated it.
    pub fn run_mapped<I, M, R, F, E>(
        &self,
        jobs: I,
        done: impl Fn(&Job) -> bool + Send,
        stop: &AtomicBool,
        map: M,
        mut on_event: F,
    ) -> Result<RunStats, E>
    where
        I: Iterator<Item = Job> + Send,
        M: Fn(JobResult) -> R + Sync,
        R: Send,
        F: FnMut(Event<R>) -> Result<(), E>,
    {
        let mut stats = RunStats::default();
        let mut skipped = 0u64;
        let result = std::thread::scope(|scope| {
            let (tx, rx) = sync_channel::<(Vec<Vec<(u64, R)>>, usize)>(2);
            // The planner pulls chunks from the plan on its own thread, one chunk ahead of the
            // runner, so planning the next chunk overlaps running this one.
            let (chunk_tx, chunk_rx) = sync_channel::<Vec<Job>>(1);
            let planner = scope.spawn(move || {
                let mut chunks = self.chunks(jobs, done);
                loop {
                    if stop.load(Ordering::SeqCst) {
                        return chunks.skipped;
                    }
                    let Some(chunk) = chunks.next() else {
                        return chunks.skipped;
                    };
                    if chunk_tx.send(chunk).is_err() {
                        return chunks.skipped;
                    }
                }
            });
            let map = &map;
            let producer = scope.spawn(move || {
                for chunk in chunk_rx.iter() {
                    if stop.load(Ordering::SeqCst) {
                        return true;
                    }
                    let out = self.run_chunk(chunk, map);
                    if tx.send(out).is_err() {
                        return true;
                    }
                }
                stop.load(Ordering::SeqCst)
            });
            let mut outcome = Ok(());
            for (lists, batches) in rx.iter() {
                let results = PlanOrder::new(lists);
                let n = results.len();
                for r in results {
                    if let Err(e) = on_event(Event::JobDone(r)) {
                        outcome = Err(e);
                        break;
                    }
                }
                if outcome.is_err() {
                    break;
                }
                stats.jobs += n as u64;
                if let Err(e) = on_event(Event::ChunkDone { jobs: n, batches }) {
                    outcome = Err(e);
                    break;
                }
            }
            drop(rx);
            let stopped = producer.join().unwrap_or(true);
            skipped = planner.join().unwrap_or(0);
            stats.stopped = stopped || outcome.is_err();
            outcome
        });
        stats.skipped = skipped;
        stats.operators_built = self.cache.built();
        result.map(|()| stats)
    }

    /// Runs one chunk; returns its results (plan index, mapped result), as lists each in plan
    /// order (see [`PlanOrder`]), and the number of batches.
    ///
    /// The jobs of a chunk that share an operator are cut, in plan order, into batches of
    /// `batch_jobs`; groups in first-appearance order, so the batches are deterministic. Every
    /// vector is allocated at its final size and each job is moved into its batch once: a chunk's
    /// jobs and results are megabytes, and fresh memory (page faults) was a good part of a
    /// short run's time.
    fn run_chunk<M, R>(&self, chunk: Vec<Job>, map: &M) -> (Vec<Vec<(u64, R)>>, usize)
    where
        M: Fn(JobResult) -> R + Sync,
        R: Send,
    {
        let mapped = |r: JobResult| (r.job.index, map(r));
        // Converting the gains is per job and independent: on the workers.
        let prepared: Vec<Prepared> = self
            .pool
            .install(|| chunk.into_par_iter().map(|job| self.prepare(job)).collect());
        let mut index: HashMap<&OperatorKey, usize> = HashMap::new();
        let mut sizes: Vec<usize> = Vec::new();
        let group_of: Vec<Option<usize>> = prepared
            .iter()
            .map(|p| {
                let k = p.key.as_ref()?;
                let g = *index.entry(k).or_insert_with(|| {
                    sizes.push(0);
                    sizes.len() - 1
                });
                sizes[g] += 1;
                Some(g)
            })
            .collect();
        drop(index);
        let batch = self.options.batch_jobs;
        // Group g's batches are first[g].., all full but its last.
        let mut first = Vec::with_capacity(sizes.len());
        let mut batches: Vec<Vec<Prepared>> = Vec::new();
        for &size in &sizes {
            first.push(batches.len());
            for b in 0..size.div_ceil(batch) {
                batches.push(Vec::with_capacity(batch.min(size - b * batch)));
            }
        }
        let mut placed = vec![0usize; sizes.len()];
        let mut rejected = Vec::new();
        for (p, g) in prepared.into_iter().zip(group_of) {
            match g {
                Some(g) => {
                    batches[first[g] + placed[g] / batch].push(p);
                    placed[g] += 1;
                }
                None => {
                    let msg = p.law.err().map(|e| e.to_string()).unwrap_or_default();
                    rejected.push(mapped(failed(
                        p.job,
                        Termination::InvalidInput(core_error(&msg)),
                        msg,
                    )));
                }
            }
        }
        let n_batches = batches.len();
        let study = self.study;
        // One batch per rayon task. Left to itself rayon cut the batches into four runs of
        // consecutive batches on two threads (bench-e3: 16 batches, 10-20 ms, each), and a run,
        // once started, cannot be stolen: the thread that finished first idled until the other's
        // run ended, at the end of every chunk (2.5-17% of a bench-e3 chunk's batch phase; 0.2-5%
        // one batch per task).
        let mut lists: Vec<Vec<(u64, R)>> = self.pool.install(|| {
            batches
                .into_par_iter()
                .with_max_len(1)
                .map(|b| self.run_batch(study, b).into_iter().map(mapped).collect())
                .collect()
        });
        lists.push(rejected);
        (lists, n_batches)
    }

    fn prepare(&self, job: Job) -> Prepared {
        let (m, r) = (job.plant.model.outputs(), job.plant.model.inputs());
        let law = convert::normalised_law(&job, m, r);
        let key = law.as_ref().ok().map(|law| OperatorKey {
            plant_index: job.plant.plant_index,
            point_index: job.plant.point_index,
            dt_bits: job.sampling.dt.to_bits(),
            n_samples: job.sampling.n_samples,
            lead: match job.run.lead {
                ilc_study::Lead::Auto => None,
                ilc_study::Lead::Samples(n) => Some(n),
            },
            k2_bits: (0..law.k2.ncols())
                .flat_map(|j| (0..law.k2.nrows()).map(move |i| (i, j)))
                .map(|(i, j)| (law.k2[(i, j)] + 0.0).to_bits())
                .collect(),
        });
        Prepared { job, law, key }
    }

    fn run_batch(&self, study: &Study, batch: Vec<Prepared>) -> Vec<JobResult> {
        let start = Instant::now();
        let first = &batch[0];
        let key = first
            .key
            .clone()
            .expect("batched jobs have an operator key");
        let k2 = first
            .law
            .as_ref()
            .expect("batched jobs have a law")
            .k2
            .clone();
        let job0 = first.job.clone();
        let built = self.cache.get_or_build(&key, || {
            let plant = convert::core_plant(&job0).map_err(|e| match e {
                ConvertError::Core(c) => c,
                other => core_error(&other.to_string()),
            })?;
            let n = job0.sampling.n_samples;
            let kernel = kernel_for(
                self.study.kernel,
                plant.state_space(),
                plant.n_outputs(),
                plant.n_inputs(),
                n,
            );
            // Only the dense kernel reads the N x N lifted matrices: build them for it alone.
            plant
                .operator(n, convert::lead(&job0), &k2, kernel.needs_dense())
                .map(Arc::new)
        });
        let op = match built {
            Ok(op) => op,
            Err(e) => {
                let ill = matches!(e, ilc_core::CoreError::SingularFeedthrough { .. });
                return batch
                    .into_iter()
                    .map(|p| {
                        let t = if ill {
                            Termination::IllPosed(e.clone())
                        } else {
                            Termination::InvalidInput(e.clone())
                        };
                        failed(p.job, t, e.to_string())
                    })
                    .collect();
            }
        };
        let (m, r) = (op.n_outputs(), op.n_inputs());
        // Inputs of every job: reference samples, initial input, settings. The jobs of a
        // batch share (plant point, dt, N), so each distinct reference is sampled once and
        // each distinct (run, perturbation) block converted once; the jobs borrow them. A
        // job whose inputs cannot be built becomes a failed row; the rest run together.
        let mut shared = SharedInputs::default();
        let mut ready = Vec::with_capacity(batch.len());
        let mut out = Vec::with_capacity(batch.len());
        for p in batch {
            let (ri, si) = shared.index(&p.job, study, m, r);
            let error = match (
                &shared.references[ri].samples,
                &shared.settings[si].initial_input,
                &p.law,
            ) {
                (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => Some(e.to_string()),
                _ => None,
            };
            match (error, p.law) {
                (None, Ok(law)) => ready.push((p.job, ri, si, law)),
                (error, _) => {
                    let msg = error.unwrap_or_default();
                    out.push(failed(
                        p.job,
                        Termination::InvalidInput(core_error(&msg)),
                        msg,
                    ));
                }
            }
        }
        if !ready.is_empty() {
            let inputs: Vec<JobInput<'_>> = ready
                .iter()
                .map(|(job, ri, si, law)| {
                    let yd = shared.references[*ri].samples.as_ref();
                    let yd = yd.expect("checked above");
                    let SharedSettings {
                        initial_input,
                        settings,
                        ..
                    } = &shared.settings[*si];
                    let u1 = initial_input.as_ref().expect("checked above");
                    JobInput {
                        reference: yd.as_ref(),
                        initial_input: u1.as_ref().map(|u| u.as_ref()),
                        x0: if job.plant.x0.iter().all(|&x| x == 0.0) {
                            None
                        } else {
                            Some(&job.plant.x0)
                        },
                        law,
                        settings,
                        seed: job.seed,
                    }
                })
                .collect();
            let kernel = kernel_for(
                study.kernel,
                op.plant(),
                op.n_outputs(),
                op.n_inputs(),
                op.n_samples(),
            );
            let mut k = kernel.instantiate(&op);
            let outcomes = run_batch_with_kernel(&op, &inputs, k.as_mut(), Par::Seq);
            drop(inputs);
            let wall = start.elapsed().as_micros() as u64 / ready.len().max(1) as u64;
            for ((job, ..), outcome) in ready.into_iter().zip(outcomes) {
                let error = match &outcome.termination {
                    Termination::IllPosed(e) | Termination::InvalidInput(e) => Some(e.to_string()),
                    _ => None,
                };
                out.push(JobResult {
                    job,
                    outcome,
                    error,
                    wall_us: wall,
                });
            }
        }
        out
    }
}

/// A plan cut into the chunks [`Executor::run`] runs one after another (see
/// [`Executor::chunks`]).
pub struct Chunks<'s, I, D> {
    jobs: I,
    done: D,
    case: CaseWork<'s>,
    chunk_jobs: usize,
    budget: f64,
    ramp: f64,
    /// Jobs skipped so far because `done` said they were done.
    pub skipped: u64,
}

impl<I: Iterator<Item = Job>, D: Fn(&Job) -> bool> Iterator for Chunks<'_, I, D> {
    type Item = Vec<Job>;

    fn next(&mut self) -> Option<Vec<Job>> {
        let cap = (self.chunk_jobs as f64 / self.ramp).ceil().max(1.0) as usize;
        let mut chunk = Vec::with_capacity(cap.min(4096));
        let mut work = 0.0;
        for job in self.jobs.by_ref() {
            if (self.done)(&job) {
                self.skipped += 1;
                continue;
            }
            work += self.case.of(&job).0;
            chunk.push(job);
            if chunk.len() >= cap || work * self.ramp >= self.budget {
                break;
            }
        }
        self.ramp = (self.ramp / 2.0).max(1.0);
        (!chunk.is_empty()).then_some(chunk)
    }
}

/// The results of a chunk in plan order: a merge, by plan index, of lists that are each in plan
/// order (a chunk's batches and its rejected jobs), through a heap of the lists' next indices.
struct PlanOrder<R> {
    lists: Vec<std::vec::IntoIter<(u64, R)>>,
    /// (plan index of a list's next result, the list), smallest first.
    heads: BinaryHeap<Reverse<(u64, usize)>>,
    /// The next (plan index, result) of each list in `heads`.
    next: Vec<Option<(u64, R)>>,
    len: usize,
}

impl<R> PlanOrder<R> {
    fn new(lists: Vec<Vec<(u64, R)>>) -> Self {
        let len = lists.iter().map(Vec::len).sum();
        let mut lists: Vec<_> = lists.into_iter().map(Vec::into_iter).collect();
        let next: Vec<Option<(u64, R)>> = lists.iter_mut().map(Iterator::next).collect();
        let heads = (next.iter().enumerate())
            .filter_map(|(i, r)| r.as_ref().map(|(index, _)| Reverse((*index, i))))
            .collect();
        Self {
            lists,
            heads,
            next,
            len,
        }
    }

    fn len(&self) -> usize {
        self.len
    }
}

impl<R> Iterator for PlanOrder<R> {
    type Item = R;

    fn next(&mut self) -> Option<R> {
        let Reverse((_, i)) = self.heads.pop()?;
        let r = std::mem::replace(&mut self.next[i], self.lists[i].next());
        if let Some((index, _)) = &self.next[i] {
            self.heads.push(Reverse((*index, i)));
        }
        self.len -= 1;
        r.map(|(_, r)| r)
    }
}

/// The kernel that runs an operator: the study's forced choice, or the cost model's
/// ([`ilc_core::choose_kernel`]) for `kernel = "auto"`. Depends only on the operator, never on
/// the batch, so results do not depend on threads or shards.
pub fn kernel_for(
    kernel: Kernel,
    plant: Option<&ilc_core::DiscretePlant>,
    m: usize,
    r: usize,
    n_samples: usize,
) -> ilc_core::Kernel {
    // The state-space kernel runs on the structural states only (its cost is theirs); a plant
    // given by Markov parameters (`None`) has no state-space kernel.
    let n = plant.map(|p| p.structural_states().len());
    choose(kernel, &KernelCost::estimate(n_samples, n, m, r))
}

/// The study's kernel setting resolved against the cost model's estimates.
pub(crate) fn choose(kernel: Kernel, cost: &KernelCost) -> ilc_core::Kernel {
    match kernel {
        Kernel::Dense => ilc_core::Kernel::DenseLifted,
        Kernel::StateSpace => ilc_core::Kernel::StateSpace,
        Kernel::Fft => ilc_core::Kernel::Fft,
        Kernel::Auto => cost.cheapest(),
    }
}

/// A job input that ilc-core never saw (reference, initial input, dt) as the core error the
/// rejected outcome carries; the row's `error` column holds the full message.
fn core_error(message: &str) -> ilc_core::CoreError {
    ilc_core::CoreError::InvalidSetting {
        field: "job input",
        value: message.to_string(),
        why: "the job's inputs could not be built",
    }
}

fn failed(job: Job, termination: Termination, message: String) -> JobResult {
    JobResult {
        job,
        outcome: JobOutcome::rejected(termination, ilc_core::Kernel::DenseLifted.name()),
        error: Some(message),
        wall_us: 0,
    }
}

/// Whether a study records anything beyond the summary row.
pub fn records_curves(record: Record) -> bool {
    !matches!(record, Record::Summary)
}
