//! The lifted runner against the independent time-domain state-space simulator.

mod common;

use common::*;
use ilc_core::*;
use proptest::prelude::*;

/// Runs both simulators on the case from `seed` for `trials` trials and returns the largest
/// disagreement |e_lifted - e_sim| relative to the largest |e| seen so far in the run
/// (absolute near zero), or None when the case is skipped (ill-conditioned feedthrough or
/// values beyond 1e100).
fn disagreement(seed: u64, trials: usize, e0: E0Convention) -> Option<f64> {
    let case = random_case(seed);
    let (m, r) = (case.plant.n_outputs(), case.plant.n_inputs());
    let law = case.law.normalise(&case.gains, m, r).unwrap();
    let op = match Operator::new(&case.plant, case.n_samples, Lead::Fixed(case.lead), &law.k2) {
        Ok(op) => op,
        Err(CoreError::SingularFeedthrough { .. }) => return None,
        Err(e) => panic!("unexpected error {e}"),
    };
    if op.feedthrough_condition() > 1e6 {
        return None;
    }
    assert_eq!(
        op.relative_degree(),
        Some(case.lead),
        "the generator builds plants of the requested lead"
    );
    let mut settings = record_all(trials);
    settings.e0 = e0;
    let job = JobInput {
        reference: case.reference.as_ref(),
        initial_input: Some(case.initial_input.as_ref()),
        x0: Some(&case.x0),
        law: &law,
        settings: &settings,
        seed,
    };
    let out = run_job(&op, &job);
    let sim = simulate_time_domain(&Simulation {
        plant: &case.plant,
        law: case.law,
        gains: &case.gains,
        lead: case.lead,
        reference: case.reference.as_ref(),
        initial_input: Some(case.initial_input.as_ref()),
        x0: Some(&case.x0),
        trials,
        e0,
    })
    .unwrap();
    if sim
        .iter()
        .any(|t| max_abs(&t.e) > 1e100 || max_abs(&t.u) > 1e100)
    {
        return None;
    }
    assert_eq!(out.termination, Termination::MaxTrials);
    assert_eq!(out.signals.len(), trials);
    let mut scale_e = 1e-300_f64;
    let mut scale_u = 1e-300_f64;
    let mut worst = 0.0_f64;
    for (k, (lifted, reference)) in out.signals.iter().zip(&sim).enumerate() {
        assert_eq!(lifted.trial, k + 1);
        scale_e = scale_e.max(max_abs(&reference.e));
        scale_u = scale_u.max(max_abs(&reference.u));
        let de = max_abs(&(&lifted.e - &reference.e)) / scale_e;
        let du = max_abs(&(&lifted.u - &reference.u)) / scale_u;
        worst = worst.max(de).max(du);
    }
    Some(worst)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Random stable and unstable plants, SISO and MIMO, D = 0 and D != 0, lead 0-2, all
    /// four laws, random scalar/matrix gains, random x0 and initial input: every trial's
    /// error (and input) agrees to 1e-9 relative over 20-25 trials.
    #[test]
    fn lifted_runner_matches_time_domain_recursion(seed in any::<u64>(), extra in 0usize..6, zero_e0 in any::<bool>()) {
        let e0 = if zero_e0 { E0Convention::Zero } else { E0Convention::RepeatFirst };
        if let Some(d) = disagreement(seed, 20 + extra, e0) {
            prop_assert!(d < 1e-9, "seed {seed}: disagreement {d:e}");
        }
    }
}

/// Covers the generator's space deterministically and reports the worst disagreement.
#[test]
fn worst_disagreement_over_fixed_seeds() {
    let mut worst = 0.0_f64;
    let mut ran = 0;
    let mut by_lead = [0usize; 3];
    for seed in 0..300u64 {
        let case = random_case(seed);
        if let Some(d) = disagreement(seed, 25, E0Convention::RepeatFirst) {
            ran += 1;
            by_lead[case.lead] += 1;
            worst = worst.max(d);
        }
    }
    eprintln!("simulator disagreement: worst {worst:e} over {ran} cases (lead 0/1/2: {by_lead:?})");
    assert!(ran >= 250, "too many skipped cases: {ran}");
    assert!(by_lead.iter().all(|&c| c >= 50));
    assert!(worst < 1e-9, "worst disagreement {worst:e}");
}
