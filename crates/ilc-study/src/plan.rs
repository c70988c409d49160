//! The planner: a lazy mixed-radix walk over plant cases x references x gain points x
//! replicates. The product is never materialised; each job is built when it is reached.
//!
//! Order (outermost first): plant (file order), the plant's family point, its sampling point
//! (dt, then length), reference, law (file order), gain point (last gain axis fastest),
//! replicate. Jobs sharing a lifted operator (plant, N, K2) are therefore adjacent.

use std::collections::HashSet;
use std::sync::Arc;

use serde::Serialize;

use crate::error::CountOverflow;
use crate::key::{job_key, job_seed, plant_digest, Digest, JobKey, KeyParts};
use crate::law::{Gains, LawKind};
use crate::plant::{PlantPoint, Sampling};
use crate::reference::Reference;
use crate::settings::{Perturbation, RunSettings};
use crate::shard::Shard;
use crate::study::Study;

/// One unit of work: a plant point on a time grid, a reference, a law with its gains, run
/// settings, and a replicate number with its seed.
#[derive(Clone, Debug)]
pub struct Job {
    /// Stable content hash (see [`crate::key`]).
    pub key: JobKey,
    /// Position in the whole plan (not the shard), 0-based.
    pub index: u64,
    /// The plant point (shared by the jobs of one plant case).
    pub plant: Arc<PlantPoint>,
    /// The time grid.
    pub sampling: Sampling,
    /// The reference.
    pub reference: Arc<Reference>,
    /// Index of the reference in `study.references`.
    pub reference_index: usize,
    /// The law.
    pub law: LawKind,
    /// Index of the law entry in `study.laws` (for its label).
    pub law_index: usize,
    /// The gains (only those the law takes are `Some`).
    pub gains: Gains,
    /// Run settings (shared).
    pub run: Arc<RunSettings>,
    /// Perturbation settings (shared).
    pub perturbation: Arc<Perturbation>,
    /// Replicate number, 0-based.
    pub replicate: u32,
    /// Seed for this job's random draws, from the perturbation seed, the key and the replicate.
    pub seed: u64,
}

/// Lazy iterator over a study's jobs (optionally one shard of them).
pub struct Jobs<'s> {
    study: &'s Study,
    shard: Shard,
    plant: usize,
    case: u64,
    reference: usize,
    law: usize,
    point: u64,
    replicate: u32,
    index: u64,
    current: Option<(Arc<PlantPoint>, Sampling, Digest)>,
    gains: Gains,
    first_point: Vec<Option<Option<u64>>>,
    done: bool,
}

impl Study {
    /// All jobs, lazily, in plan order.
    pub fn jobs(&self) -> Jobs<'_> {
        self.jobs_in(Shard::ALL)
    }

    /// The jobs of one shard (key mod n == i), lazily, in plan order.
    pub fn jobs_in(&self, shard: Shard) -> Jobs<'_> {
        let mut j = Jobs {
            study: self,
            shard,
            plant: 0,
            case: 0,
            reference: 0,
            law: 0,
            point: 0,
            replicate: 0,
            index: 0,
            current: None,
            gains: Gains::default(),
            first_point: vec![None; self.laws.len()],
            done: self.plants.is_empty() || self.references.is_empty() || self.laws.is_empty(),
        };
        if !j.done {
            j.load_plant();
            if !j.first_law() {
                j.done = true;
            }
        }
        j
    }
}

impl Jobs<'_> {
    fn load_plant(&mut self) {
        let spec = &self.study.plants[self.plant];
        let ns = spec.sampling_len().unwrap_or(1).max(1);
        let point = spec.point(self.plant, self.case / ns);
        let sampling = spec.sampling(self.case % ns);
        let digest = plant_digest(&point);
        self.current = Some((Arc::new(point), sampling, digest));
    }

    /// Next accepted point >= `from` of law `l`.
    fn next_point(&self, l: usize, from: u64) -> Option<u64> {
        let law = &self.study.laws[l];
        let n = law.grid_len()?;
        (from..n).find(|&i| law.accepts(&law.point(i)))
    }

    fn first_of(&mut self, l: usize) -> Option<u64> {
        if let Some(f) = self.first_point[l] {
            return f;
        }
        let f = self.next_point(l, 0);
        self.first_point[l] = Some(f);
        f
    }

    /// Positions on the first law with an accepted point; false if there is none.
    fn first_law(&mut self) -> bool {
        for l in 0..self.study.laws.len() {
            if let Some(p) = self.first_of(l) {
                self.law = l;
                self.point = p;
                self.gains = self.study.laws[l].point(p);
                return true;
            }
        }
        false
    }

    /// Moves to the next gain point (over laws); false when the laws wrap around.
    fn advance_gain(&mut self) -> bool {
        if let Some(p) = self.next_point(self.law, self.point + 1) {
            self.point = p;
            self.gains = self.study.laws[self.law].point(p);
            return true;
        }
        for l in self.law + 1..self.study.laws.len() {
            if let Some(p) = self.first_of(l) {
                self.law = l;
                self.point = p;
                self.gains = self.study.laws[l].point(p);
                return true;
            }
        }
        self.first_law();
        false
    }

    fn advance(&mut self) {
        self.index += 1;
        self.replicate += 1;
        if self.replicate < self.study.perturbation.replicates {
            return;
        }
        self.replicate = 0;
        if self.advance_gain() {
            return;
        }
        self.reference += 1;
        if self.reference < self.study.references.len() {
            return;
        }
        self.reference = 0;
        self.case += 1;
        loop {
            let cases = self.study.plants[self.plant].case_len().unwrap_or(0);
            if self.case < cases {
                break;
            }
            self.case = 0;
            self.plant += 1;
            if self.plant >= self.study.plants.len() {
                self.done = true;
                return;
            }
        }
        self.load_plant();
    }

    fn build(&self) -> Job {
        let s = self.study;
        let (plant, sampling, pd) = self
            .current
            .as_ref()
            .expect("a plant is loaded while not done");
        let law = &s.laws[self.law];
        let key = job_key(&KeyParts {
            plant: pd,
            sampling: *sampling,
            reference: &s.reference_digests[self.reference],
            law: law.kind,
            gains: &self.gains,
            run: &s.run_digest,
            perturbation: &s.perturbation,
            replicate: self.replicate,
        });
        Job {
            key,
            index: self.index,
            plant: plant.clone(),
            sampling: *sampling,
            reference: s.references[self.reference].clone(),
            reference_index: self.reference,
            law: law.kind,
            law_index: self.law,
            gains: self.gains,
            run: s.run.clone(),
            perturbation: s.perturbation.clone(),
            replicate: self.replicate,
            seed: job_seed(s.perturbation.seed.unwrap_or(0), key, self.replicate),
        }
    }
}

impl Iterator for Jobs<'_> {
    type Item = Job;
    fn next(&mut self) -> Option<Job> {
        while !self.done {
            let job = self.build();
            self.advance();
            if self.shard.contains(job.key) {
                return Some(job);
            }
        }
        None
    }
}

/// Assumptions behind the run-time estimate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EstimateBasis {
    /// Worker threads.
    pub threads: usize,
    /// Sustained GFLOP/s of one thread on lifted matrix-vector products.
    pub gflops_per_thread: f64,
}

impl Default for EstimateBasis {
    fn default() -> Self {
        Self {
            threads: 1,
            gflops_per_thread: 1.0,
        }
    }
}

/// What `ilc-sweep plan` reports.
///
/// Estimates assume the dense lifted kernel: per plant case with m outputs, r inputs and N
/// samples, an operator stores G and T = (I + G K2)^-1 G (Nm x Nr each) and (I + G K2)^-1
/// (Nm x Nm) densely: 8 N^2 (2 m r + m^2) bytes. Building one costs about 2 N^2 m^2 (m + r)
/// flops (block forward substitution on the Toeplitz first block column); one trial costs
/// about N^2 (m^2 + m r) flops (two lower-triangular products). Every job is assumed to run
/// all `max_trials` (jobs that stop early cost less), so time is an upper estimate:
/// flops / (threads x GFLOP/s per thread).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlanSummary {
    /// Study name.
    pub study: String,
    /// The shard summarised (`"i/n"`), or `None` for the whole plan.
    pub shard: Option<String>,
    /// Jobs (in the shard).
    pub jobs: u64,
    /// Trials at most over all jobs: jobs x max_trials_per_job.
    pub max_trials: u64,
    /// `run.max_trials`.
    pub max_trials_per_job: u32,
    /// Distinct lifted operators (plant case x distinct K2).
    pub operators: u64,
    /// False when `operators` is an upper bound (a gain grid was too large to enumerate).
    pub operators_exact: bool,
    /// Plant cases (family points x sampling points, over all plants).
    pub plant_cases: u64,
    /// References.
    pub references: u64,
    /// Gain points over all laws, after constraints.
    pub gain_points: u64,
    /// Replicates per point.
    pub replicates: u32,
    /// Bytes of the largest single operator.
    pub largest_operator_bytes: u64,
    /// Bytes of all distinct operators together (if all were kept).
    pub all_operators_bytes: u64,
    /// Signal buffers of one running job (u_k, u_k+1, w, e_k-1, e_k, e_k+1, y, r) at the largest case.
    pub job_workspace_bytes: u64,
    /// Peak memory if each thread holds one operator and one job workspace.
    pub memory_estimate_bytes: u64,
    /// Floating-point operations at most.
    pub flops_estimate: f64,
    /// Seconds at most, on the basis below.
    pub runtime_estimate_seconds: f64,
    /// Assumptions of the estimate.
    pub basis: EstimateBasis,
}

/// Cost model of one plant case.
#[derive(Clone, Copy)]
struct CaseCost {
    operator_bytes: f64,
    workspace_bytes: f64,
    build_flops: f64,
    trial_flops: f64,
}

fn case_cost(p: &PlantPoint, s: Sampling) -> CaseCost {
    let (m, r) = (p.model.outputs() as f64, p.model.inputs() as f64);
    let n = s.n_samples as f64;
    CaseCost {
        operator_bytes: 8.0 * n * n * (2.0 * m * r + m * m),
        workspace_bytes: 8.0 * n * (5.0 * m + 3.0 * r),
        build_flops: 2.0 * n * n * m * m * (m + r),
        trial_flops: n * n * (m * m + m * r),
    }
}

/// Largest number of gain points enumerated to count distinct K2 values exactly.
const K2_ENUMERATION_CAP: u64 = 10_000_000;

impl Study {
    /// Distinct values of K2 = lp2 - ld2 over all laws' (accepted) gain points, and whether
    /// the count is exact (it is an upper bound when a grid exceeds 10^7 points).
    pub fn distinct_k2(&self) -> (u64, bool) {
        let mut set: HashSet<u64> = HashSet::new();
        let mut extra: u64 = 0;
        let mut exact = true;
        for law in &self.laws {
            if law.kind != LawKind::Fast {
                set.insert(0.0f64.to_bits());
                continue;
            }
            let n = law.grid_len().unwrap_or(u64::MAX);
            if law.constraints.is_empty() {
                // only the axes holding lp2 or ld2 matter
                let idx: Vec<usize> = law
                    .axes
                    .iter()
                    .enumerate()
                    .filter(|(_, a)| {
                        a.gains.iter().any(|g| {
                            matches!(g, crate::law::GainName::Lp2 | crate::law::GainName::Ld2)
                        })
                    })
                    .map(|(i, _)| i)
                    .collect();
                let sub: u64 = idx
                    .iter()
                    .map(|&i| law.axes[i].len())
                    .try_fold(1u64, |a, b| a.checked_mul(b))
                    .unwrap_or(u64::MAX);
                if sub > K2_ENUMERATION_CAP {
                    extra = extra.saturating_add(sub);
                    exact = false;
                    continue;
                }
                for j in 0..sub {
                    let mut g = Gains::default();
                    let mut rem = j;
                    for &i in idx.iter().rev() {
                        let a = &law.axes[i];
                        let k = rem % a.len();
                        rem /= a.len();
                        for (name, grid) in a.gains.iter().zip(&a.grids) {
                            g.set(*name, grid.get(k));
                        }
                    }
                    set.insert(g.k2().to_bits());
                }
            } else if n <= K2_ENUMERATION_CAP {
                for i in 0..n {
                    let g = law.point(i);
                    if law.accepts(&g) {
                        set.insert(g.k2().to_bits());
                    }
                }
            } else {
                extra = extra.saturating_add(n);
                exact = false;
            }
        }
        ((set.len() as u64).saturating_add(extra), exact)
    }

    /// The plan's size and cost estimate, for the whole plan (`shard = None`, closed form:
    /// O(plant cases + axes), plus the constraint and K2 enumerations described on
    /// [`Study::job_count`] and [`Study::distinct_k2`]) or one shard (walks every job's key:
    /// O(jobs)).
    pub fn summary(
        &self,
        shard: Option<Shard>,
        basis: EstimateBasis,
    ) -> Result<PlanSummary, CountOverflow> {
        let max_trials = self.run.max_trials;
        let plant_cases = self.plant_cases().ok_or(CountOverflow {
            what: "plant cases".into(),
        })?;
        let gain_points = self.law_points().ok_or(CountOverflow {
            what: "gain points".into(),
        })?;
        let (k2, k2_exact) = self.distinct_k2();
        let per_case_jobs = (self.references.len() as f64)
            * gain_points as f64
            * f64::from(self.perturbation.replicates);
        let mut largest = 0f64;
        let mut all_ops = 0f64;
        let mut workspace = 0f64;
        let mut flops = 0f64;
        let jobs;
        let operators;
        let mut exact = k2_exact;
        match shard {
            None => {
                jobs = self.job_count()?;
                operators = plant_cases.saturating_mul(k2);
                for (pi, p) in self.plants.iter().enumerate() {
                    let nf = p.family_len().unwrap_or(0);
                    let ns = p.sampling_len().unwrap_or(0);
                    // sizes depend on (m, r, N) only: one family point represents all
                    let point = p.point(pi, 0);
                    for s in 0..ns {
                        let c = case_cost(&point, p.sampling(s));
                        largest = largest.max(c.operator_bytes);
                        workspace = workspace.max(c.workspace_bytes);
                        all_ops += c.operator_bytes * nf as f64 * k2 as f64;
                        flops += nf as f64
                            * (c.build_flops * k2 as f64
                                + per_case_jobs * f64::from(max_trials) * c.trial_flops);
                    }
                }
            }
            Some(sh) => {
                let mut n = 0u64;
                let mut ops: HashSet<(usize, u64, usize, u64, u64)> = HashSet::new();
                let mut last: Option<(usize, u64, usize, u64)> = None;
                let mut cost = None;
                for job in self.jobs_in(sh) {
                    n += 1;
                    let case = (
                        job.plant.plant_index,
                        job.plant.point_index,
                        job.sampling.n_samples,
                        job.sampling.dt.to_bits(),
                    );
                    if last != Some(case) || cost.is_none() {
                        last = Some(case);
                        cost = Some(case_cost(&job.plant, job.sampling));
                    }
                    let Some(c) = cost else { continue };
                    workspace = workspace.max(c.workspace_bytes);
                    flops += f64::from(max_trials) * c.trial_flops;
                    if ops.insert((case.0, case.1, case.2, case.3, job.gains.k2().to_bits())) {
                        largest = largest.max(c.operator_bytes);
                        all_ops += c.operator_bytes;
                        flops += c.build_flops;
                    }
                }
                jobs = n;
                operators = ops.len() as u64;
                exact = true;
            }
        }
        let threads = basis.threads.max(1);
        let runtime = flops / (threads as f64 * basis.gflops_per_thread.max(1e-9) * 1e9);
        Ok(PlanSummary {
            study: self.name.clone(),
            shard: shard.map(|s| s.to_string()),
            jobs,
            max_trials: jobs.saturating_mul(u64::from(max_trials)),
            max_trials_per_job: max_trials,
            operators,
            operators_exact: exact,
            plant_cases,
            references: self.references.len() as u64,
            gain_points,
            replicates: self.perturbation.replicates,
            largest_operator_bytes: largest as u64,
            all_operators_bytes: all_ops.min(u64::MAX as f64) as u64,
            job_workspace_bytes: workspace as u64,
            memory_estimate_bytes: ((largest + workspace) * threads as f64).min(u64::MAX as f64)
                as u64,
            flops_estimate: flops,
            runtime_estimate_seconds: runtime,
            basis: EstimateBasis {
                threads,
                gflops_per_thread: basis.gflops_per_thread,
            },
        })
    }
}
