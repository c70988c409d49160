//! Operators built from Markov parameters alone (`Operator::from_markov`): a plant given by
//! the Markov parameters of a state-space model runs every trial exactly as that model does
//! (zero initial state), on the dense and the FFT kernel; the bounds are the same; bad
//! Markov input is an error, not a panic; long horizons need no N x N matrix.

mod common;

use common::*;
use faer::{Mat, Par};
use ilc_core::*;
use proptest::prelude::*;

fn run_with(kernel: Kernel, op: &Operator, jobs: &[JobInput<'_>]) -> Vec<JobOutcome> {
    let mut k = kernel.instantiate(op);
    run_batch_with_kernel(op, jobs, k.as_mut(), Par::Seq)
}

/// Every number of an outcome as bits, plus the kernel's name.
fn fingerprint(o: &JobOutcome) -> (String, Vec<u64>) {
    let mut v = vec![
        o.trials_run as u64,
        o.violations as u64,
        o.max_ratio.to_bits(),
    ];
    for c in &o.curves {
        v.extend(c.iter().map(|x| x.to_bits()));
    }
    for x in o.final_norms.iter().chain(&o.best_norms) {
        v.push(x.to_bits());
    }
    for s in &o.signals {
        for m in [&s.e, &s.u, &s.y] {
            for j in 0..m.ncols() {
                for i in 0..m.nrows() {
                    v.push(m[(i, j)].to_bits());
                }
            }
        }
    }
    (format!("{} {}", o.kernel, o.termination.code()), v)
}

/// The case of `seed` run on its state-space operator and on the operator built from the same
/// plant's Markov parameters, with x0 = 0 and measurement noise (no x0 perturbation: a Markov
/// plant has no state). Returns the largest relative disagreement of e and u (against the
/// state-space operator's dense run) over every trial of every kernel of the Markov operator,
/// or `None` for an ill-conditioned loop or a run that grows past 1e100.
fn markov_disagreement(seed: u64, trials: usize) -> Option<f64> {
    let case = random_case(seed);
    let (m, r) = (case.plant.n_outputs(), case.plant.n_inputs());
    let law = case.law.normalise(&case.gains, m, r).unwrap();
    let lead = Lead::Fixed(case.lead);
    let ss = match Operator::new(&case.plant, case.n_samples, lead, &law.k2) {
        Ok(op) => op,
        Err(CoreError::SingularFeedthrough { .. }) => return None,
        Err(e) => panic!("unexpected error {e}"),
    };
    if ss.feedthrough_condition() > 1e6 {
        return None;
    }
    let h = markov_parameters(&case.plant, case.n_samples + 5);
    let mk = Operator::from_markov(
        h.as_ref(),
        m,
        case.plant.dt(),
        case.n_samples,
        lead,
        &law.k2,
    )
    .unwrap();
    assert_eq!(mk.n_states(), 0);
    assert!(mk.plant().is_none());
    assert_eq!(mk.markov(), ss.markov(), "the first N blocks, bit for bit");
    assert_eq!(mk.relative_degree(), ss.relative_degree());
    assert_eq!(
        mk.bounds(&law),
        ss.bounds(&law),
        "bounds read only the Markov blocks"
    );

    let mut settings = record_all(trials);
    settings.perturbation = Perturbation {
        x0_sigma: 0.0,
        noise_sigma: 0.01,
    };
    let jobs: Vec<JobInput<'_>> = (0..3)
        .map(|k| JobInput {
            reference: case.reference.as_ref(),
            initial_input: Some(case.initial_input.as_ref()),
            x0: None,
            law: &law,
            settings: &settings,
            seed: seed.wrapping_add(k),
        })
        .collect();
    let reference = run_with(Kernel::DenseLifted, &ss, &jobs);
    if reference
        .iter()
        .flat_map(|o| &o.signals)
        .any(|t| max_abs(&t.e) > 1e100 || max_abs(&t.u) > 1e100)
    {
        return None;
    }
    // The dense and FFT kernels read only the Markov blocks: on the same blocks they give the
    // same bits whichever constructor built the operator.
    for kernel in [Kernel::DenseLifted, Kernel::Fft] {
        let a = run_with(kernel, &ss, &jobs);
        let b = run_with(kernel, &mk, &jobs);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(
                fingerprint(x),
                fingerprint(y),
                "seed {seed}, {}",
                kernel.name()
            );
        }
    }
    // Independently: the Markov operator against the state-space recursion, which never
    // forms a Markov parameter.
    let lanes = run_with(Kernel::StateSpace, &ss, &jobs);
    let mut worst = 0.0_f64;
    for kernel in [Kernel::DenseLifted, Kernel::Fft] {
        for (a, b) in run_with(kernel, &mk, &jobs).iter().zip(&lanes) {
            assert_eq!(a.trials_run, b.trials_run);
            assert_eq!(a.termination, b.termination);
            let (mut se, mut su) = (1e-300_f64, 1e-300_f64);
            for (x, y) in a.signals.iter().zip(&b.signals) {
                se = se.max(max_abs(&y.e));
                su = su.max(max_abs(&y.u));
                let d = (max_abs(&(&x.e - &y.e)) / se).max(max_abs(&(&x.u - &y.u)) / su);
                worst = worst.max(d);
            }
        }
    }
    Some(worst)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    /// For all random plants (n <= 3, m, r <= 2, leads 0-2), laws and gains.
    #[test]
    fn markov_operator_runs_as_its_state_space_plant(seed in any::<u64>()) {
        if let Some(worst) = markov_disagreement(seed, 8) {
            prop_assert!(worst <= 1e-9, "seed {seed}: {worst:e}");
        }
    }
}

#[test]
fn markov_operator_on_fixed_seeds() {
    let mut ran = 0;
    for seed in 0..40 {
        if let Some(worst) = markov_disagreement(seed, 10) {
            assert!(worst <= 1e-9, "seed {seed}: {worst:e}");
            ran += 1;
        }
    }
    assert!(ran >= 20, "only {ran} of 40 cases ran");
}

fn e3(n: usize) -> DiscretePlant {
    ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(2.0 / (n - 1) as f64)
    .unwrap()
}

#[test]
fn bad_markov_input_is_an_error() {
    let k2 = Mat::<f64>::zeros(1, 1);
    let h = Mat::<f64>::from_fn(10, 1, |i, _| if i == 1 { 1.0 } else { 0.5 });
    // Fewer blocks than samples.
    let e = Operator::from_markov(h.as_ref(), 1, 0.1, 11, Lead::Auto, &k2).unwrap_err();
    assert!(
        matches!(
            e,
            CoreError::MarkovShape {
                n_samples: 11,
                rows: 10,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("h_0..h_(N-1)"), "{e}");
    // Not whole blocks of m = 3 rows.
    let e = Operator::from_markov(h.as_ref(), 3, 0.1, 3, Lead::Auto, &k2).unwrap_err();
    assert!(
        matches!(e, CoreError::MarkovShape { outputs: 3, .. }),
        "{e}"
    );
    // No outputs.
    let e = Operator::from_markov(h.as_ref(), 0, 0.1, 3, Lead::Auto, &k2).unwrap_err();
    assert!(matches!(e, CoreError::MarkovShape { .. }), "{e}");
    // dt.
    for dt in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = Operator::from_markov(h.as_ref(), 1, dt, 5, Lead::Auto, &k2).unwrap_err();
        assert!(
            matches!(e, CoreError::InvalidSetting { field: "dt", .. }),
            "{dt}: {e}"
        );
    }
    // Non-finite parameters.
    let mut bad = h.clone();
    bad[(3, 0)] = f64::NAN;
    let e = Operator::from_markov(bad.as_ref(), 1, 0.1, 5, Lead::Auto, &k2).unwrap_err();
    assert!(matches!(e, CoreError::NonFinite { .. }), "{e}");
    // Every parameter zero: no coupling.
    let zero = Mat::<f64>::zeros(10, 1);
    let e = Operator::from_markov(zero.as_ref(), 1, 0.1, 10, Lead::Auto, &k2).unwrap_err();
    assert!(
        matches!(e, CoreError::NoInputOutputCoupling { n_samples: 10 }),
        "{e}"
    );
    // K2 of the wrong shape.
    let k2_bad = Mat::<f64>::zeros(2, 1);
    let e = Operator::from_markov(h.as_ref(), 1, 0.1, 5, Lead::Auto, &k2_bad).unwrap_err();
    assert!(matches!(e, CoreError::GainShape { .. }), "{e}");
    // The relative degree is read from the blocks: h_0 = 0.5 here, so lead 0.
    let op = Operator::from_markov(h.as_ref(), 1, 0.1, 5, Lead::Auto, &k2).unwrap();
    assert_eq!(
        (op.relative_degree(), op.lead(), op.n_samples()),
        (Some(0), 0, 5)
    );
}

#[test]
fn state_space_kernel_on_a_markov_operator_is_the_fft_kernel() {
    let n = 201;
    let plant = e3(n);
    let k2 = Mat::<f64>::zeros(1, 1);
    let h = markov_parameters(&plant, n);
    let op = Operator::from_markov(h.as_ref(), 1, plant.dt(), n, Lead::Auto, &k2).unwrap();
    assert_eq!(
        Kernel::StateSpace.instantiate(&op).name(),
        Kernel::Fft.name()
    );
    // And the cost model never picks the state-space kernel without a state-space model.
    for n in [100, 201, 1000, 20_000] {
        assert_ne!(choose_kernel(n, None, 1, 1), Kernel::StateSpace, "N = {n}");
    }
}

#[test]
fn long_markov_horizon_runs_without_dense_matrices() {
    // A 10 s trial at 2 kHz: N = 20,001 Markov parameters of E3 (lead 0, D = 1).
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
    let law = Law::Fast
        .normalise(
            &Gains {
                lp1: Gain::Scalar(0.5),
                ld1: Gain::Scalar(0.0),
                lp2: Gain::Scalar(0.2),
                ld2: Gain::Scalar(0.0),
            },
            1,
            1,
        )
        .unwrap();
    let h = markov_parameters(&plant, n);
    let mk = Operator::from_markov(h.as_ref(), 1, plant.dt(), n, Lead::Auto, &law.k2).unwrap();
    let ss = Operator::new_structured(&plant, n, Lead::Auto, &law.k2).unwrap();
    let yd = Mat::from_fn(n, 1, |i, _| (i as f64 * 5e-4 * 3.0).sin());
    let settings = RunSettings {
        max_trials: 4,
        tolerance: 0.0,
        stop_at_tolerance: false,
        divergence_threshold: f64::INFINITY,
        recorded_norms: vec![Norm::Lp(2.0), Norm::Sup],
        ..RunSettings::default()
    };
    let job = JobInput {
        reference: yd.as_ref(),
        initial_input: None,
        x0: None,
        law: &law,
        settings: &settings,
        seed: 1,
    };
    let fft = run_with(Kernel::Fft, &mk, std::slice::from_ref(&job));
    let lanes = run_with(Kernel::StateSpace, &ss, std::slice::from_ref(&job));
    assert!(!mk.dense_built(), "no N x N matrix for the FFT kernel");
    assert!(mk.heap_bytes() < 64 * n * 8, "{} bytes", mk.heap_bytes());
    assert_eq!(fft[0].kernel, Kernel::Fft.name());
    assert_eq!(fft[0].trials_run, 4);
    for (a, b) in fft[0].curves.iter().zip(&lanes[0].curves) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-9 * y.abs(), "{x} vs {y}");
        }
    }
}
