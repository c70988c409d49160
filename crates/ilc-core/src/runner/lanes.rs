//! The runner's lane path: deterministic jobs on the state-space kernel stay in SIMD lanes
//! (lane-major buffers, [`LaneBlock`]) for all of their trials.
//!
//! The job-major path ([`super::Batch`]) hands the kernel job columns every trial, which the
//! kernel transposes into lanes and back, and then forms the learning input, the next input and
//! every norm job by job. Here a block of jobs is filled once (reference term, initial input,
//! gains), every trial is one fused pass of the kernel ([`StateSpaceLanes::lane_next`]) and the
//! bookkeeping reads the pass's norm sums: the whole block's at once ([`LaneBook`]) when its jobs
//! share their settings, as they do unless a batch mixes run blocks, otherwise job by job
//! ([`JobState::record_trial`]). The arithmetic is the job-major path's operation for operation,
//! so outcomes are bit-identical to it (`tests/kernels.rs` checks every number of every outcome).
//!
//! Each block runs its own trial loop to the end; a job that stops has its lane zeroed (it then
//! computes zeros, never denormals or NaNs), and the block ends when all its jobs have stopped.

use super::lane_book::{BlockTrial, LaneBook};
use super::{new_state, reference_term, JobInput, JobOutcome, JobState, Samples, TrialNorms};
use crate::kernel::{
    LaneBlock, LaneLaw, LaneSums, StateSpaceLanes, LANES, NARROW_LANES, TAIL_LANES,
};
use crate::law::E0Convention;
use crate::norm::{lp_root, Norm, LP_DIRECT_FLOOR};
use crate::operator::Operator;

/// What the lane path needs the same for every job of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Switches {
    e0: E0Convention,
    has_kd: bool,
}

/// The shared switches of deterministic `jobs`, or `None` when they differ (the job-major path
/// then runs them: a lane's learning terms are applied for the whole block).
pub(super) fn switches(jobs: &[&JobInput<'_>]) -> Option<Switches> {
    let first = jobs.first()?;
    let sw = Switches {
        e0: first.settings.e0,
        has_kd: first.law.kd.is_some(),
    };
    jobs.iter()
        .all(|j| j.settings.e0 == sw.e0 && j.law.kd.is_some() == sw.has_kd)
        .then_some(sw)
}

/// Runs validated deterministic `jobs` sharing `op` in lane blocks; outcomes in input order.
pub(super) fn run(
    op: &Operator,
    ss: &StateSpaceLanes,
    jobs: &[&JobInput<'_>],
    sw: Switches,
    kernel: &'static str,
) -> Vec<JobOutcome> {
    let mut states: Vec<JobState> = jobs.iter().map(|j| new_state(op, j, kernel)).collect();
    let (n, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
    let mut d = Driver {
        op,
        ss,
        sw,
        lam: op.lead(),
        term: vec![0.0; n * m],
        term_of: None,
        x0: vec![0.0; op.n_states()],
        amax: vec![0.0; n],
    };
    // The blocks of this thread's previous batch, when they fit (a block's buffers are a few
    // hundred kB: allocating them per batch would page-fault on every batch).
    let mut blocks = BLOCKS.with(|b| std::mem::take(&mut *b.borrow_mut()));
    blocks.keep_fitting(n, m, r);
    // Full blocks as wide as this CPU's vector registers suit (results do not depend on it).
    let c0 = if ss.runner_lanes() == LANES {
        d.full_blocks(&mut blocks.wide, jobs, &mut states)
    } else {
        d.full_blocks(&mut blocks.narrow, jobs, &mut states)
    };
    let rest = jobs[c0..].chunks(TAIL_LANES);
    for (jobs, states) in rest.zip(states[c0..].chunks_mut(TAIL_LANES)) {
        let blk = blocks.tail.get_or_insert_with(|| LaneBlock::new(n, m, r));
        d.block(blk, jobs, states);
    }
    BLOCKS.with(|b| *b.borrow_mut() = blocks);
    states.into_iter().map(|s| s.outcome).collect()
}

/// Lane blocks kept between the batches a thread runs: full blocks of [`LANES`] or
/// [`NARROW_LANES`] jobs (as the CPU's instruction set suits), and a tail block.
#[derive(Default)]
struct Blocks {
    wide: Option<LaneBlock<LANES>>,
    narrow: Option<LaneBlock<NARROW_LANES>>,
    tail: Option<LaneBlock<TAIL_LANES>>,
}

impl Blocks {
    /// Drops the blocks whose buffers do not fit a batch of this shape.
    fn keep_fitting(&mut self, n_samples: usize, m: usize, r: usize) {
        self.wide = self.wide.take().filter(|b| b.fits(n_samples, m, r));
        self.narrow = self.narrow.take().filter(|b| b.fits(n_samples, m, r));
        self.tail = self.tail.take().filter(|b| b.fits(n_samples, m, r));
    }
}

thread_local! {
    static BLOCKS: std::cell::RefCell<Blocks> = const {
        std::cell::RefCell::new(Blocks { wide: None, narrow: None, tail: None })
    };
}

/// Where a reference's samples are (the same view means the same values: the job inputs of a
/// batch borrow them for the whole batch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ReferenceView {
    ptr: *const f64,
    rows: usize,
    cols: usize,
    row_stride: isize,
    col_stride: isize,
}

impl ReferenceView {
    fn of(m: faer::MatRef<'_, f64>) -> Self {
        Self {
            ptr: m.as_ptr(),
            rows: m.nrows(),
            cols: m.ncols(),
            row_stride: m.row_stride(),
            col_stride: m.col_stride(),
        }
    }
}

/// Scratch shared by the blocks of one batch.
struct Driver<'o> {
    op: &'o Operator,
    ss: &'o StateSpaceLanes,
    sw: Switches,
    lam: usize,
    /// One job's reference term (N m).
    term: Vec<f64>,
    /// The reference `term` was computed from (with initial state `x0`): the jobs of a batch
    /// share their reference's samples, so most of them reuse it.
    term_of: Option<ReferenceView>,
    /// One job's initial state.
    x0: Vec<f64>,
    /// One job's per-sample maxima (for the norms without lane sums).
    amax: Vec<f64>,
}

impl Driver<'_> {
    /// Runs the leading full blocks of `W` jobs of a batch in `blk` (made on first use);
    /// returns how many jobs they took (the rest go to tail blocks).
    fn full_blocks<const W: usize>(
        &mut self,
        blk: &mut Option<LaneBlock<W>>,
        jobs: &[&JobInput<'_>],
        states: &mut [JobState],
    ) -> usize {
        let (n, m, r) = (self.op.n_samples(), self.op.n_outputs(), self.op.n_inputs());
        let full = jobs.chunks_exact(W).zip(states.chunks_exact_mut(W));
        for (jobs, states) in full {
            let blk = blk.get_or_insert_with(|| LaneBlock::new(n, m, r));
            self.block(blk, jobs, states);
        }
        jobs.len() / W * W
    }

    /// All trials of up to `W` jobs (lane l = `jobs[l]`). Every lane's reference term, initial
    /// input and gains are written here (zeros for lanes without a job); the errors are
    /// computed before they are read, so what an earlier block left in `blk` does not matter.
    fn block<const W: usize>(
        &mut self,
        blk: &mut LaneBlock<W>,
        jobs: &[&JobInput<'_>],
        states: &mut [JobState],
    ) {
        let op = self.op;
        let (n, m, r) = (op.n_samples(), op.n_outputs(), op.n_inputs());
        let (lam, dt, rm) = (self.lam, op.dt(), r * m);
        for l in 0..W {
            let Some((job, st)) = jobs.get(l).zip(states.get(l)) else {
                blk.clear_inputs(l);
                continue;
            };
            let view = ReferenceView::of(job.reference);
            let x0_of = |k: usize| job.x0.map_or(0.0, |x0| x0[k]);
            let same_x0 =
                (self.x0.iter().enumerate()).all(|(k, x)| x.to_bits() == x0_of(k).to_bits());
            if self.term_of != Some(view) || !same_x0 {
                for (k, x) in self.x0.iter_mut().enumerate() {
                    *x = x0_of(k);
                }
                reference_term(op, job, &self.x0, &mut self.term);
                self.term_of = Some(view);
            }
            for (row, &v) in blk.r.iter_mut().zip(&self.term) {
                row[l] = v;
            }
            // The initial input, tested once per job rather than once per sample.
            match job.initial_input {
                None => blk.u[..n * r].iter_mut().for_each(|row| row[l] = 0.0),
                Some(u1) => {
                    for i in 0..n {
                        for k in 0..r {
                            blk.u[i * r + k][l] = u1[(i, k)];
                        }
                    }
                }
            }
            let g = &st.gains;
            for q in 0..rm {
                blk.ld1[q][l] = g[q];
                blk.k1[q][l] = g[rm + q];
                blk.kd[q][l] = if self.sw.has_kd { g[2 * rm + q] } else { 0.0 };
            }
        }
        self.ss.lane_first(blk, lam);
        let mut live = [false; W];
        live[..jobs.len()].fill(true);
        // Lanes whose job stopped this trial: zeroed only if the block runs on.
        let mut stopped = [false; W];
        // Jobs with the same settings (the usual block) are booked lane-major, together.
        let shared = jobs
            .first()
            .map(|j| j.settings)
            .filter(|s| (jobs.iter()).all(|j| std::ptr::eq(j.settings, *s) || j.settings == *s));
        let isa = self.ss.isa();
        let mut book = shared.map(|s| LaneBook::<W>::new(s, isa, states, lam, n, dt));
        let (mut u_finite, mut stops) = ([false; W], std::array::from_fn(|_| None));
        let mut trial = 1;
        loop {
            for l in 0..jobs.len() {
                if !live[l] {
                    continue;
                }
                let (job, st) = (jobs[l], &mut states[l]);
                if let Some(sig) = st.outcome.signals.iter_mut().find(|t| t.trial == trial) {
                    sig.fill(job.reference, |row| blk.e_new[row][l], |row| blk.u[row][l]);
                }
                u_finite[l] = blk.inputs_finite(l);
                if book.is_none() {
                    let mut norms = LaneNorms::new(blk, l, lam, dt, &mut self.amax);
                    stops[l] =
                        st.record_trial(job.settings, trial, lam, n, &mut norms, u_finite[l]);
                }
            }
            let any_stop = match &mut book {
                Some(b) => {
                    let t = BlockTrial {
                        blk,
                        trial,
                        live: &live,
                        u_finite: &u_finite,
                    };
                    b.record(&t, &mut self.amax, states, &mut stops)
                }
                None => stops.iter().any(Option::is_some),
            };
            if any_stop {
                for (l, st) in states.iter_mut().enumerate() {
                    if let Some(t) = stops[l].take() {
                        st.finish(t, trial);
                        live[l] = false;
                        stopped[l] = true;
                    }
                }
            }
            if !live.contains(&true) {
                break;
            }
            for (l, s) in stopped.iter_mut().enumerate() {
                if std::mem::take(s) {
                    blk.clear_lane(l);
                }
            }
            trial += 1;
            let first_update = trial == 2;
            let law = LaneLaw {
                lam,
                use_prev: !(first_update && self.sw.e0 == E0Convention::Zero),
                prev_is_cur: first_update && self.sw.e0 == E0Convention::RepeatFirst,
                has_kd: self.sw.has_kd,
            };
            self.ss.lane_next(blk, law);
        }
    }
}

/// [`TrialNorms`] of one lane of a block: L1, L2 and sup from the pass's sums (as
/// [`Norm::eval_maxima`] forms them), every other norm and the rare rescaled sums from the
/// lane's per-sample maxima.
pub(super) struct LaneNorms<'a, const W: usize> {
    blk: &'a LaneBlock<W>,
    lane: usize,
    lam: usize,
    dt: f64,
    amax: &'a mut [f64],
    have_amax: bool,
    /// The lane's sums over all samples and over the controllable ones, once formed: a trial
    /// asks for several norms of each part.
    all: Option<LaneSums>,
    ctrl: Option<LaneSums>,
}

impl<'a, const W: usize> LaneNorms<'a, W> {
    /// Lane `lane`'s norms of the trial just computed in `blk` (`amax`: N samples of scratch).
    pub(super) fn new(
        blk: &'a LaneBlock<W>,
        lane: usize,
        lam: usize,
        dt: f64,
        amax: &'a mut [f64],
    ) -> Self {
        Self {
            blk,
            lane,
            lam,
            dt,
            amax,
            have_amax: false,
            all: None,
            ctrl: None,
        }
    }

    /// The lane's sums over all samples, or over the controllable ones (the same for lam = 0).
    #[inline(always)]
    fn sums(&mut self, controllable: bool) -> LaneSums {
        let controllable = controllable && self.lam > 0;
        let slot = if controllable {
            &mut self.ctrl
        } else {
            &mut self.all
        };
        match *slot {
            Some(s) => s,
            None => *slot.insert(self.blk.sums(self.lane, controllable, self.lam)),
        }
    }

    fn general(&mut self, norm: Norm, part: Samples) -> f64 {
        if !self.have_amax {
            self.blk.sample_maxima(self.lane, self.amax);
            self.have_amax = true;
        }
        let a = match part {
            Samples::All => &self.amax[..],
            Samples::Controllable => &self.amax[self.lam..],
            Samples::Uncontrollable => &self.amax[..self.lam],
        };
        norm.eval_maxima(a, self.dt)
    }
}

impl<const W: usize> TrialNorms for LaneNorms<'_, W> {
    // Inlined into the bookkeeping, where `part` is a constant at every call and the norm one of
    // the job's few: a call each cost about 50 instructions, three per lane and trial.
    #[inline(always)]
    fn eval(&mut self, norm: Norm, part: Samples) -> f64 {
        let sup = matches!(norm, Norm::Sup) || matches!(norm, Norm::Lp(p) if p.is_infinite());
        if part == Samples::Uncontrollable {
            return if self.lam == 0 {
                norm.eval_maxima(&[], self.dt)
            } else if sup {
                self.blk.uncontrollable_sup(self.lane)
            } else {
                self.general(norm, part)
            };
        }
        let s = self.sums(part == Samples::Controllable);
        let direct = match norm {
            _ if sup => return s.sup,
            Norm::Lp(1.0) => s.l1,
            Norm::Lp(2.0) => s.l2,
            _ => return self.general(norm, part),
        };
        let p = if let Norm::Lp(p) = norm { p } else { 1.0 };
        if direct.is_finite() && direct > LP_DIRECT_FLOOR {
            lp_root(direct, self.dt, p)
        } else if direct == 0.0 && s.sup == 0.0 {
            // Every sample exactly zero (a job converged to the last bit): what the general
            // way returns, without its pass over the samples.
            lp_root(0.0, self.dt, p)
        } else {
            self.general(norm, part)
        }
    }
}
