//! The lane path's per-trial bookkeeping of a whole block of jobs that share their settings.
//!
//! [`JobState::record_trial`] takes one job's trial at a time: its norms, curves, best norms,
//! ratio checks (a square root and three divisions per job on bench-e3, each feeding a
//! comparison) and stop rules, one job after the other. Here a block's trial is taken norm by
//! norm across its lanes: the norms from the pass's sums for all lanes at once, each ratio
//! check's step for all lanes at once ([`RatioLanes::step`], the code the job-major path runs
//! with one lane), the stop rules ([`stop_rule`], shared as well) lane by lane only in a trial
//! where one of them may act, and per lane only the curves. Compiled for the lane kernel's
//! instruction set (its `isa_dispatch!`), the lane loops take four (AVX2) or eight (AVX-512)
//! lanes an instruction. What a lane cannot take from the sums (NaN
//! or underflowing sums, norms other than L1, L2 and sup) it takes from [`LaneNorms::eval`], the
//! job-by-job evaluation. Outcomes are the job-by-job ones bit for bit (`tests/kernels.rs`
//! compares every field).

use super::lanes::LaneNorms;
use super::TrialNorms;
use super::{stop_rule, JobState, RatioBounds, RatioLanes, RunSettings, Samples, Termination};
use crate::kernel::{isa_dispatch, lane_path_compiled, BlockSums, Isa, LaneBlock};
use crate::norm::{lp_root, Norm, LP_DIRECT_FLOOR};

/// How a norm's value comes out of a block's sums.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FromSums {
    /// The sup norm: the largest per-sample maximum.
    Sup,
    /// L1 (p = 1) or L2 (p = 2) from the direct sums where they are finite and above the floor.
    Direct(f64),
    /// Every lane evaluates it itself.
    No,
}

impl FromSums {
    fn of(norm: Norm) -> Self {
        match norm {
            Norm::Sup => Self::Sup,
            Norm::Lp(p) if p.is_infinite() => Self::Sup,
            Norm::Lp(p) if p == 1.0 || p == 2.0 => Self::Direct(p),
            _ => Self::No,
        }
    }
}

/// The bookkeeping state of one block's jobs (lane l = job l), written into their
/// [`JobState`]s when they stop.
pub(super) struct LaneBook<'s, const W: usize> {
    s: &'s RunSettings,
    /// The instruction set the book runs on (the lane kernel's).
    isa: Isa,
    lam: usize,
    dt: f64,
    floor_factor: f64,
    /// How each recorded norm comes out of the sums.
    kinds: Vec<FromSums>,
    /// This trial's recorded norms (`final_norms` once a job stops), per norm.
    now: Vec<[f64; W]>,
    best: Vec<[f64; W]>,
    best_trial: Vec<[usize; W]>,
    /// Each ratio check: its norm, the index of that norm among the recorded ones, its state.
    checks: Vec<(Norm, usize, RatioLanes<W>)>,
    bounds: RatioBounds<W>,
    /// A ratio check's norms of this trial over the controllable samples (lam > 0).
    ctrl_values: [f64; W],
    unc_sup: [f64; W],
    ctrl_sup: [f64; W],
    applicable: [bool; W],
    trials_to_tol: [Option<usize>; W],
    sup_idx: Option<usize>,
    tol_idx: Option<usize>,
}

impl<'s, const W: usize> LaneBook<'s, W> {
    /// The book of `states` (lane l = `states[l]`; at most `W`, all before trial 1), whose jobs
    /// all run with settings `s`, on the lane kernel's instruction set `isa`.
    pub(super) fn new(
        s: &'s RunSettings,
        isa: Isa,
        states: &[JobState],
        lam: usize,
        n: usize,
        dt: f64,
    ) -> Self {
        let nn = s.recorded_norms.len();
        let mut bounds = RatioBounds::none();
        let mut applicable = [false; W];
        for (l, st) in states.iter().enumerate() {
            bounds.set(l, &st.outcome.bounds);
            applicable[l] = st.outcome.bound_check_applicable;
        }
        let first = states.first();
        let checks = first.map_or(Vec::new(), |st| {
            (st.outcome.ratio_checks.iter().zip(&st.ratio_idx))
                .map(|(c, &k)| (c.norm, k, RatioLanes::new()))
                .collect()
        });
        Self {
            s,
            isa,
            lam,
            dt,
            floor_factor: 8.0 * n as f64 * f64::EPSILON,
            kinds: s
                .recorded_norms
                .iter()
                .map(|&nm| FromSums::of(nm))
                .collect(),
            now: vec![[f64::NAN; W]; nn],
            best: vec![[f64::INFINITY; W]; nn],
            best_trial: vec![[0; W]; nn],
            checks,
            bounds,
            ctrl_values: [0.0; W],
            unc_sup: [0.0; W],
            ctrl_sup: [0.0; W],
            applicable,
            trials_to_tol: [None; W],
            sup_idx: first.and_then(|st| st.sup_idx),
            tol_idx: first.and_then(|st| st.tol_idx),
        }
    }

    /// Records trial `t` of the block (as [`JobState::record_trial`] does for each live job) and
    /// applies the stop rules: `stops[l]` is why lane l's job stops, if it does (its state is
    /// then written into `states[l]`; the caller ends it). Returns whether a job stopped.
    pub(super) fn record(
        &mut self,
        t: &BlockTrial<'_, W>,
        amax: &mut [f64],
        states: &mut [JobState],
        stops: &mut [Option<Termination>; W],
    ) -> bool {
        record_on(self.isa, self, t, amax, states, stops)
    }

    /// Lane `l`'s state after trial `trial` into its job's.
    fn write(&self, l: usize, trial: usize, st: &mut JobState) {
        let out = &mut st.outcome;
        out.trials_run = trial;
        for (j, (fin, (best, best_trial))) in (out.final_norms.iter_mut())
            .zip(out.best_norms.iter_mut().zip(out.best_trials.iter_mut()))
            .enumerate()
        {
            *fin = self.now[j][l];
            *best = self.best[j][l];
            *best_trial = self.best_trial[j][l];
        }
        out.uncontrollable_error_sup = self.unc_sup[l];
        out.controllable_error_sup = self.ctrl_sup[l];
        out.bound_check_applicable = self.applicable[l];
        out.trials_to_tol = self.trials_to_tol[l];
        out.converged = out.trials_to_tol.is_some();
        for (dst, (_, _, ratio)) in st.ratios.iter_mut().zip(&self.checks) {
            *dst = ratio.lane(l);
        }
    }
}

/// A block's trial as the book takes it: the block after the trial's pass, the trial's number,
/// the lanes whose jobs still run and whether each lane's inputs are finite.
pub(super) struct BlockTrial<'a, const W: usize> {
    pub(super) blk: &'a LaneBlock<W>,
    pub(super) trial: usize,
    pub(super) live: &'a [bool; W],
    pub(super) u_finite: &'a [bool; W],
}

isa_dispatch!(
    /// [`record_body`] on the lane kernel's instruction set, for the block widths its lane
    /// trials are compiled for: the lane loops then take four (AVX2) or eight (AVX-512) lanes an
    /// instruction, with the same values (no operation is fused that is not a `mul_add`).
    fn record_on => record_body(
        book: &mut LaneBook<'_, W>,
        t: &BlockTrial<'_, W>,
        amax: &mut [f64],
        states: &mut [JobState],
        stops: &mut [Option<Termination>; W],
    ) -> bool
        if lane_path_compiled
);

/// [`LaneBook::record`]'s work.
#[inline(always)]
fn record_body<const W: usize>(
    book: &mut LaneBook<'_, W>,
    t: &BlockTrial<'_, W>,
    amax: &mut [f64],
    states: &mut [JobState],
    stops: &mut [Option<Termination>; W],
) -> bool {
    let BlockTrial {
        blk,
        trial,
        live,
        u_finite,
    } = *t;
    let (lam, dt) = (book.lam, book.dt);
    let all = blk.block_sums(false, lam);
    let mut any_lane = false;
    for (now, &kind) in book.now.iter_mut().zip(&book.kinds) {
        from_sums(kind, &all, dt, now);
        any_lane |= needs_lanes(kind, &all, live);
    }
    // The lanes the sums do not serve: norms other than L1, L2 and sup, and L1/L2 where
    // the direct sum is NaN, infinite or below the floor.
    if any_lane {
        for (l, _) in live.iter().enumerate().filter(|(_, on)| **on) {
            let mut norms = LaneNorms::new(blk, l, lam, dt, amax);
            let recorded = book.s.recorded_norms.iter().zip(&book.kinds);
            for ((norm, &kind), now) in recorded.zip(book.now.iter_mut()) {
                if needs_lane(kind, &all, l) {
                    now[l] = norms.eval(*norm, Samples::All);
                }
            }
        }
    }
    for (l, st) in states.iter_mut().enumerate() {
        if live[l] {
            for (now, curve) in book.now.iter().zip(st.outcome.curves.iter_mut()) {
                curve.push(now[l]);
            }
        }
    }
    let recorded = book
        .now
        .iter()
        .zip(&mut book.best)
        .zip(&mut book.best_trial);
    for ((now, best), best_trial) in recorded {
        for l in 0..W {
            let lower = now[l] < best[l];
            best[l] = if lower { now[l] } else { best[l] };
            best_trial[l] = if lower { trial } else { best_trial[l] };
        }
    }
    // The sup of none is +0 without a lead; every sample is controllable then.
    book.unc_sup = if lam == 0 {
        [0.0; W]
    } else {
        blk.uncontrollable_sups()
    };
    let ctrl = (lam > 0).then(|| blk.block_sums(true, lam));
    book.ctrl_sup = match (book.sup_idx, &ctrl) {
        (Some(k), _) if lam == 0 => book.now[k],
        (_, Some(c)) => c.sup,
        (_, None) => all.sup,
    };
    if lam > 0 {
        for (ok, unc) in book.applicable.iter_mut().zip(&book.unc_sup) {
            *ok &= *unc == 0.0;
        }
    }
    // Theorem check on the controllable samples.
    for (norm, k, ratio) in &mut book.checks {
        let v = match &ctrl {
            None => &book.now[*k],
            Some(c) => {
                let kind = book.kinds[*k];
                from_sums(kind, c, dt, &mut book.ctrl_values);
                if needs_lanes(kind, c, live) {
                    for (l, &on) in live.iter().enumerate() {
                        if on && needs_lane(kind, c, l) {
                            let mut norms = LaneNorms::new(blk, l, lam, dt, amax);
                            book.ctrl_values[l] = norms.eval(*norm, Samples::Controllable);
                        }
                    }
                }
                &book.ctrl_values
            }
        };
        ratio.step(v, trial, book.floor_factor, &book.bounds);
    }
    // Stop rules: lane by lane only in a trial where one of them may act (a lane's first
    // trial within tolerance, a non-finite or too large error, the last trial).
    let sup = match book.sup_idx {
        Some(k) => book.now[k],
        None => all.sup,
    };
    let s = book.s;
    let mut event = trial >= s.max_trials || book.tol_idx.is_none();
    if let Some(k) = book.tol_idx {
        for l in 0..W {
            let quiet = sup[l].is_finite()
                & u_finite[l]
                & (sup[l] <= s.divergence_threshold)
                & ((book.now[k][l] > s.tolerance) | book.trials_to_tol[l].is_some());
            event |= live[l] & !quiet;
        }
    }
    if !event {
        return false;
    }
    let mut stopped = false;
    for (l, st) in states.iter_mut().enumerate() {
        if !live[l] {
            continue;
        }
        let tol_value = || match book.tol_idx {
            Some(k) => book.now[k][l],
            None => LaneNorms::new(blk, l, lam, dt, amax).eval(s.tolerance_norm, Samples::All),
        };
        let tol_at = &mut book.trials_to_tol[l];
        if let Some(t) = stop_rule(s, trial, sup[l], u_finite[l], tol_value, tol_at) {
            stops[l] = Some(t);
            book.write(l, trial, st);
            stopped = true;
        }
    }
    stopped
}

/// `kind`'s value in every lane from `sums`, as [`LaneNorms::eval`] forms it from the same sums
/// (lanes that [`needs_lane`] are overwritten by the caller).
#[inline(always)]
fn from_sums<const W: usize>(kind: FromSums, sums: &BlockSums<W>, dt: f64, out: &mut [f64; W]) {
    match kind {
        FromSums::Sup => *out = sums.sup,
        FromSums::Direct(p) => {
            let direct = if p == 1.0 { &sums.l1 } else { &sums.l2 };
            for (o, &d) in out.iter_mut().zip(direct) {
                *o = lp_root(d, dt, p);
            }
        }
        FromSums::No => {}
    }
}

/// Whether a `live` lane evaluates `kind` itself rather than from the sums.
#[inline(always)]
fn needs_lanes<const W: usize>(kind: FromSums, sums: &BlockSums<W>, live: &[bool; W]) -> bool {
    match kind {
        FromSums::Sup => false,
        FromSums::Direct(p) => {
            let direct = if p == 1.0 { &sums.l1 } else { &sums.l2 };
            let mut any = false;
            for (d, &on) in direct.iter().zip(live) {
                any |= on & !(d.is_finite() & (*d > LP_DIRECT_FLOOR));
            }
            any
        }
        FromSums::No => live.contains(&true),
    }
}

/// Whether lane `l` evaluates `kind` itself rather than from the sums.
#[inline(always)]
fn needs_lane<const W: usize>(kind: FromSums, sums: &BlockSums<W>, l: usize) -> bool {
    match kind {
        FromSums::Sup => false,
        FromSums::Direct(p) => {
            let d = if p == 1.0 { sums.l1[l] } else { sums.l2[l] };
            !(d.is_finite() && d > LP_DIRECT_FLOOR)
        }
        FromSums::No => true,
    }
}
