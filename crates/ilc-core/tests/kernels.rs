//! The trial kernels: bit-identical results whatever the batch composition, agreement between
//! kernels to 1e-9 relative on every trial, and the state-space kernel's O(N) memory.

mod common;

use common::Rng;
use common::*;
use faer::{Mat, MatRef, Par};
use ilc_core::*;
use proptest::prelude::*;

const KERNELS: [Kernel; 3] = [Kernel::DenseLifted, Kernel::StateSpace, Kernel::Fft];

fn run_with(kernel: Kernel, op: &Operator, jobs: &[JobInput<'_>]) -> Vec<JobOutcome> {
    let mut k = kernel.instantiate(op);
    run_batch_with_kernel(op, jobs, k.as_mut(), Par::Seq)
}

/// Every number of an outcome as bits (curves, final/best norms, ratios, counts, signals).
fn fingerprint(o: &JobOutcome) -> Vec<u64> {
    let mut v = vec![
        o.trials_run as u64,
        o.violations as u64,
        o.max_ratio.to_bits(),
    ];
    v.push(o.termination.code().len() as u64);
    for c in &o.curves {
        v.extend(c.iter().map(|x| x.to_bits()));
    }
    for x in o.final_norms.iter().chain(&o.best_norms) {
        v.push(x.to_bits());
    }
    v.push(o.controllable_error_sup.to_bits());
    for s in &o.signals {
        for m in [&s.e, &s.u, &s.y] {
            for j in 0..m.ncols() {
                for i in 0..m.nrows() {
                    v.push(m[(i, j)].to_bits());
                }
            }
        }
    }
    v
}

/// E3 of the publication (SISO, D = 1) on N samples over [0, 2].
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

/// A pool of 64 jobs on one operator (same K2), gains varied, half of them perturbed.
struct Pool {
    laws: Vec<NormalisedLaw>,
    settings: Vec<RunSettings>,
    yd: Mat<f64>,
    x0: Vec<f64>,
}

impl Pool {
    fn new(plant: &DiscretePlant, n: usize, k2_scale: f64) -> Self {
        let (m, r) = (plant.n_outputs(), plant.n_inputs());
        let mut rng = Rng::new(7);
        let lp2 = Mat::from_fn(r, m, |i, j| if i == j { 0.2 * k2_scale } else { 0.0 });
        let ld2 = Mat::from_fn(r, m, |i, j| if i == j { 0.1 * k2_scale } else { 0.0 });
        let mut laws = Vec::new();
        let mut settings = Vec::new();
        for j in 0..64 {
            let gains = Gains {
                lp1: Gain::Matrix(Mat::from_fn(r, m, |i, k| {
                    if i == k {
                        0.05 + 0.01 * j as f64
                    } else {
                        0.02 * rng.normal()
                    }
                })),
                ld1: Gain::Matrix(rng.mat(r, m, 0.05)),
                lp2: Gain::Matrix(lp2.clone()),
                ld2: Gain::Matrix(ld2.clone()),
            };
            laws.push(Law::Fast.normalise(&gains, m, r).unwrap());
            let mut s = record_all(12);
            s.record_signals_trials = vec![1, 6, 12];
            if j % 2 == 1 {
                s.perturbation = Perturbation {
                    x0_sigma: 0.01,
                    noise_sigma: 1e-3,
                };
            }
            settings.push(s);
        }
        let yd = Mat::from_fn(n, m, |i, a| {
            (5.0 * 2.0 * i as f64 / n as f64 + a as f64).sin()
        });
        let x0 = (0..plant.n_states()).map(|k| 0.1 * k as f64).collect();
        Self {
            laws,
            settings,
            yd,
            x0,
        }
    }

    fn job(&self, j: usize) -> JobInput<'_> {
        JobInput {
            reference: self.yd.as_ref(),
            initial_input: None,
            x0: Some(&self.x0),
            law: &self.laws[j],
            settings: &self.settings[j],
            seed: 1000 + j as u64,
        }
    }
}

/// Target jobs (deterministic and perturbed) alone, then in batches of 3, 17 and 64 with
/// different neighbours at different positions: every number bit for bit equal.
fn check_batch_independence(plant: &DiscretePlant, n: usize, kernels: &[Kernel]) {
    let op = Operator::new(plant, n, Lead::Auto, &Pool::new(plant, n, 1.0).laws[0].k2).unwrap();
    let pool = Pool::new(plant, n, 1.0);
    for &kernel in kernels {
        for target in [0usize, 1] {
            let alone = fingerprint(&run_with(kernel, &op, &[pool.job(target)])[0]);
            assert!(alone.len() > 100);
            for (size, shift) in [(3usize, 5usize), (17, 11), (64, 0), (64, 29)] {
                // Neighbours: a rotation of the pool; the target at position `pos`.
                let mut ids: Vec<usize> = (0..64)
                    .map(|k| (k + shift) % 64)
                    .filter(|&k| k != target)
                    .take(size - 1)
                    .collect();
                let pos = (shift * 7) % size;
                ids.insert(pos, target);
                let jobs: Vec<JobInput<'_>> = ids.iter().map(|&k| pool.job(k)).collect();
                let out = run_with(kernel, &op, &jobs);
                let got = fingerprint(&out[pos]);
                assert!(
                    got == alone,
                    "{}: N = {n}, job {target} differs in a batch of {size} at position {pos}",
                    kernel.name()
                );
            }
        }
    }
}

#[test]
fn dense_results_do_not_depend_on_batch_composition() {
    for n in [51, 201, 500] {
        check_batch_independence(&e3(n), n, &[Kernel::DenseLifted]);
    }
    // MIMO, lead 1.
    let mut rng = Rng::new(3);
    let plant = random_plant(&mut rng, 3, 2, 2, 1, 0.9, 0.05);
    check_batch_independence(&plant, 201, &[Kernel::DenseLifted]);
}

#[test]
fn structured_kernels_do_not_depend_on_batch_composition() {
    for n in [51, 201, 500] {
        check_batch_independence(&e3(n), n, &[Kernel::StateSpace, Kernel::Fft]);
    }
    let mut rng = Rng::new(3);
    let plant = random_plant(&mut rng, 3, 2, 2, 1, 0.9, 0.05);
    check_batch_independence(&plant, 201, &[Kernel::StateSpace, Kernel::Fft]);
}

/// Largest disagreement between `kernel` and the dense kernel over every trial of the case from
/// `seed`: signals e and u relative to the largest |.| seen so far in the run, and curves relative
/// to the largest value of that curve so far. `None`: skipped (ill-conditioned loop or > 1e100).
fn kernel_disagreement(seed: u64, trials: usize, perturbed: bool) -> Option<([f64; 2], FftPath)> {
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
    let mut settings = record_all(trials);
    if perturbed {
        settings.perturbation = Perturbation {
            x0_sigma: 0.05,
            noise_sigma: 0.01,
        };
    }
    // Three jobs, so the kernels also run with several columns.
    let x0b: Vec<f64> = case.x0.iter().map(|x| -x).collect();
    let jobs: Vec<JobInput<'_>> = (0..3)
        .map(|k| JobInput {
            reference: case.reference.as_ref(),
            initial_input: Some(case.initial_input.as_ref()),
            x0: Some(if k == 1 { &x0b } else { &case.x0 }),
            law: &law,
            settings: &settings,
            seed: seed.wrapping_add(k),
        })
        .collect();
    let dense = run_with(Kernel::DenseLifted, &op, &jobs);
    if dense
        .iter()
        .flat_map(|o| &o.signals)
        .any(|t| max_abs(&t.e) > 1e100 || max_abs(&t.u) > 1e100)
    {
        return None;
    }
    // Whether the Markov sequences of G, T and S decay (second half of the horizon no larger
    // than the first); reported separately, since the plain FFT (one block) failed on the
    // growing ones (up to 2.8e2) and the block partition of kernel/fft.rs is chosen for them.
    let n = case.n_samples;
    let decaying = [op.markov(), op.t_blocks(), op.s_blocks()]
        .iter()
        .all(|seq| {
            let half = |lo: usize, hi: usize| {
                let mut v = 0.0_f64;
                for i in lo * m..hi * m {
                    for k in 0..seq.ncols() {
                        v = v.max(seq[(i, k)].abs());
                    }
                }
                v
            };
            half(n / 2, n) <= half(0, n / 2)
        });
    // The FFT kernel as chosen, and with every head H = 0, 1, 2, 4, ... < N, each with its
    // admissible tail block B(H) and with B(H) / 2 (the error bound of kernel/fft.rs holds for
    // every block up to B(H)), always by transforms, so that the transform path runs on every
    // case (the chosen kernel sums these short horizons directly).
    let chosen = FftConvolution::new(&op);
    let (chosen_head, chosen_block) = chosen.partition();
    let path = FftPath {
        direct: chosen_head == n || chosen_block < 16,
        blocks: (n - chosen_head).div_ceil(chosen_block),
        decaying,
        columns: [0; 2],
    };
    let mut fft_kernels: Vec<FftConvolution> = vec![chosen];
    let mut head = 0;
    while head < n {
        let b = FftConvolution::tail_block_for(&op, head);
        fft_kernels.push(FftConvolution::with_partition(&op, head, b));
        if b > 1 {
            fft_kernels.push(FftConvolution::with_partition(&op, head, b / 2));
        }
        head = if head == 0 { 1 } else { 2 * head };
    }
    let mut runs: Vec<(usize, Vec<JobOutcome>)> =
        vec![(0, run_with(Kernel::StateSpace, &op, &jobs))];
    let mut columns = [0usize; 2];
    for k in &mut fft_kernels {
        runs.push((1, run_batch_with_kernel(&op, &jobs, k, Par::Seq)));
        let (direct, transformed) = k.columns_run();
        columns[0] += direct;
        columns[1] += transformed;
    }
    let mut worst = [0.0_f64; 2];
    for (ki, other) in runs {
        let name = [Kernel::StateSpace, Kernel::Fft][ki].name();
        for (a, b) in other.iter().zip(&dense) {
            assert_eq!(a.kernel, name);
            assert_eq!(a.trials_run, b.trials_run);
            assert_eq!(a.termination, b.termination);
            let (mut se, mut su) = (1e-300_f64, 1e-300_f64);
            for (x, y) in a.signals.iter().zip(&b.signals) {
                se = se.max(max_abs(&y.e));
                su = su.max(max_abs(&y.u));
                let d = (max_abs(&(&x.e - &y.e)) / se).max(max_abs(&(&x.u - &y.u)) / su);
                worst[ki] = worst[ki].max(d);
            }
            for (ca, cb) in a.curves.iter().zip(&b.curves) {
                let mut s = 1e-300_f64;
                for (x, y) in ca.iter().zip(cb) {
                    s = s.max(y.abs());
                    worst[ki] = worst[ki].max((x - y).abs() / s);
                }
            }
        }
    }
    Some((worst, FftPath { columns, ..path }))
}

/// How the FFT kernel ran a case: as chosen, directly summed or by `blocks` tail blocks;
/// whether the case's Markov sequences decay; how many columns all the FFT kernels of the case
/// summed directly and by transforms.
#[derive(Clone, Copy)]
struct FftPath {
    direct: bool,
    blocks: usize,
    decaying: bool,
    columns: [usize; 2],
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Random stable and unstable plants, SISO and MIMO, D = 0 and D != 0, lead 0-2, all four
    /// laws, random gains, x0 and initial input, deterministic and perturbed: the state-space and
    /// FFT kernels agree with the dense kernel to 1e-9 relative on every trial (the FFT kernel
    /// as chosen and with every admissible block length, growing Markov sequences included).
    /// The saved case seed = 8086356526718208024, extra = 1 (a diverging lead-2 P-type
    /// iteration whose input grows by orders of magnitude inside the first tail block) reached
    /// 1.7e-9 before the inputs' block rule checked the first block (kernel/fft.rs).
    #[test]
    fn kernels_agree_with_dense(seed in any::<u64>(), extra in 0usize..6, perturbed in any::<bool>()) {
        if let Some(([ss, fft], _)) = kernel_disagreement(seed, 15 + extra, perturbed) {
            prop_assert!(ss < 1e-9, "seed {seed}: state-space vs dense {ss:e}");
            prop_assert!(fft < 1e-9, "seed {seed}: fft vs dense {fft:e}");
        }
    }
}

/// The saved property-test case seed = 8086356526718208024, extra = 1, deterministic, run
/// explicitly: a lead-2 P-type iteration (K2 = 0, N = 37) that diverges, its input growing from
/// ~0.4 to ~1e4 along the horizon by trial 5 and to ~1e9 by trial 16. With H = 2 the tail is one
/// block of 64; the inputs' block rule once compared only neighbouring half-block maxima, left
/// the first half-block unbounded and ran it as one transform: 1.7e-9 against the dense kernel
/// by trial 16. Bounding the inputs' envelope in every block (kernel/fft.rs) brings it to ~1e-14.
#[test]
fn fft_growing_input_inside_first_block() {
    let ([ss, fft], _) = kernel_disagreement(8086356526718208024, 16, false).expect("not skipped");
    eprintln!("seed 8086356526718208024, 16 trials: state-space {ss:e}, fft {fft:e}");
    assert!(ss < 1e-9, "state-space vs dense {ss:e}");
    assert!(fft < 1e-9, "fft vs dense {fft:e}");
}

/// The generator's space on fixed seeds: reports the worst disagreement of each kernel, the
/// FFT kernel's separately on cases whose Markov sequences decay and on growing ones (where the
/// plain one-block FFT reached 2.8e2), and how the FFT kernel ran them. Both kernels agree to
/// 1e-9 on every case.
#[test]
fn worst_kernel_disagreement_over_fixed_seeds() {
    let mut worst = [0.0_f64; 3];
    let (mut ran, mut decaying_cases) = (0, 0);
    let (mut direct, mut one_block, mut several) = (0, 0, 0);
    let mut columns = [0usize; 2];
    for seed in 0..200u64 {
        if let Some((w, path)) = kernel_disagreement(seed, 20, seed % 2 == 1) {
            ran += 1;
            worst[0] = worst[0].max(w[0]);
            if path.decaying {
                decaying_cases += 1;
                worst[1] = worst[1].max(w[1]);
            } else {
                worst[2] = worst[2].max(w[1]);
            }
            columns[0] += path.columns[0];
            columns[1] += path.columns[1];
            match (path.direct, path.blocks) {
                (true, _) => direct += 1,
                (false, 1) => one_block += 1,
                _ => several += 1,
            }
        }
    }
    eprintln!(
        "kernel disagreement vs dense over {ran} cases: state-space {:e}; fft {:e} on {decaying_cases} \
         decaying cases, {:e} on the growing ones (fft as chosen: {direct} direct, {one_block} one \
         block, {several} several blocks; with every head and admissible block, {} kernel calls' \
         columns by transforms, {} directly)",
        worst[0], worst[1], worst[2], columns[1], columns[0]
    );
    assert!(ran >= 150, "too many skipped cases: {ran}");
    assert!(
        decaying_cases >= 50 && ran - decaying_cases >= 10,
        "too few decaying or growing cases: {decaying_cases} of {ran}"
    );
    assert!(
        columns[1] >= columns[0] / 4,
        "transforms ran too rarely: {columns:?}"
    );
    assert!(worst.iter().all(|&w| w < 1e-9), "worst {worst:?}");
}

/// N = 20,000 (a 10 s trial at 2 kHz): the state-space kernel runs on an operator that never
/// builds an N x N matrix, holds O(N) memory, and its first trials equal the time-domain simulator's.
#[test]
fn state_space_kernel_runs_long_horizons_without_dense_matrices() {
    let n = 20_000;
    let plant = ContinuousPlant::from_rows(
        &[vec![-2.0, 3.0], vec![0.0, 1.0]],
        &[vec![1.0], vec![0.0]],
        &[vec![2.0, 0.0]],
        &[vec![1.0]],
    )
    .unwrap()
    .zoh(5e-4)
    .unwrap();
    // Slightly unstable plant over 10 s: use a short horizon's worth of growth-free reference.
    let law = Law::Fast
        .normalise(&Gains::scalars(0.3, 0.1, 0.2, 0.1), 1, 1)
        .unwrap();
    let op = Operator::new_structured(&plant, n, Lead::Auto, &law.k2).unwrap();
    assert_eq!(choose_kernel(n, Some(2), 1, 1), Kernel::StateSpace);
    let yd = Mat::from_fn(n, 1, |i, _| (5.0 * 5e-4 * i as f64).sin());
    let mut settings = record_all(3);
    settings.recorded_norms = vec![Norm::Lp(2.0), Norm::Sup];
    let jobs: Vec<JobInput<'_>> = (0..2)
        .map(|k| JobInput {
            reference: yd.as_ref(),
            initial_input: None,
            x0: None,
            law: &law,
            settings: &settings,
            seed: k,
        })
        .collect();
    let out = run_with(Kernel::StateSpace, &op, &jobs);
    assert!(!op.dense_built(), "no N x N matrix was built");
    // Markov parameters and free response only: O(N n) doubles (a dense G alone would be 3.2 GB).
    assert!(op.heap_bytes() < 64 * n * 8, "{} bytes", op.heap_bytes());
    assert_eq!(out[0].trials_run, 3);
    assert_eq!(out[0].kernel, "state-space");
    let sim = simulate_time_domain(&Simulation {
        plant: &plant,
        law: Law::Fast,
        gains: &Gains::scalars(0.3, 0.1, 0.2, 0.1),
        lead: 0,
        reference: yd.as_ref(),
        initial_input: None,
        x0: None,
        trials: 3,
        e0: E0Convention::RepeatFirst,
    })
    .unwrap();
    let mut scale = 1e-300_f64;
    for (t, s) in out[0].signals.iter().zip(&sim) {
        scale = scale.max(max_abs(&s.e));
        let d = max_abs(&(&t.e - &s.e)) / scale;
        assert!(d < 1e-9, "trial {}: {d:e}", t.trial);
    }
    assert_eq!(fingerprint(&out[0]), fingerprint(&out[1]));
}

/// The cost model: state space when a model exists and N is not tiny relative to n; dense
/// when only Markov parameters are known and N is moderate; FFT for long Markov-only horizons.
#[test]
fn cost_model_choices() {
    assert_eq!(choose_kernel(201, Some(2), 1, 1), Kernel::StateSpace);
    assert_eq!(choose_kernel(201, None, 1, 1), Kernel::DenseLifted);
    assert_eq!(choose_kernel(20_000, None, 1, 1), Kernel::Fft);
    // A model whose order is comparable to N: the lifted GEMM is cheaper.
    assert_eq!(choose_kernel(20, Some(200), 1, 1), Kernel::DenseLifted);
    let c = KernelCost::estimate(100_000, Some(2), 2, 2);
    assert!(
        c.dense.is_infinite(),
        "dense is no candidate beyond the memory limit"
    );
    for k in KERNELS {
        assert!(!k.name().is_empty());
    }
}

/// Two copies of E3, the second's state also seen by the first output (D = I), on N samples
/// over [0, 2]: slowly varying Markov sequences, as E3's.
fn e3_mimo(n: usize) -> DiscretePlant {
    ContinuousPlant::from_rows(
        &[
            vec![-2.0, 3.0, 0.0, 0.0],
            vec![0.0, 1.0, 0.0, 0.0],
            vec![0.0, 0.0, -2.0, 3.0],
            vec![0.0, 0.0, 0.0, 1.0],
        ],
        &[
            vec![1.0, 0.0],
            vec![0.0, 0.0],
            vec![0.0, 1.0],
            vec![0.0, 0.0],
        ],
        &[vec![2.0, 0.0, 0.5, 0.0], vec![0.0, 0.0, 2.0, 0.0]],
        &[vec![1.0, 0.0], vec![0.0, 1.0]],
    )
    .unwrap()
    .zoh(2.0 / (n - 1) as f64)
    .unwrap()
}

/// Two inputs, two outputs, three states, coupled, D = 0 (lead 1), sampled at 0.05.
fn coupled_mimo() -> DiscretePlant {
    DiscretePlant::new(
        Mat::from_fn(3, 3, |i, j| {
            [[0.6, 0.2, 0.0], [-0.1, 0.5, 0.3], [0.0, 0.1, -0.4]][i][j]
        }),
        Mat::from_fn(3, 2, |i, j| [[1.0, 0.0], [0.3, 1.0], [0.0, 0.5]][i][j]),
        Mat::from_fn(2, 3, |i, j| [[1.0, 0.0, 0.5], [0.2, 1.0, 0.0]][i][j]),
        Mat::zeros(2, 2),
        0.05,
    )
    .unwrap()
}

/// Long horizons by the FFT kernel against the state-space kernel (which agrees with the dense
/// one to ~1e-14 above), 4 trials: E3 at N = 20,000 (slowly varying Markov sequences: the plain
/// FFT, H = 0 and one block), a coarsely sampled fast plant at N = 4000 (a fast initial decay:
/// a short directly summed head, long tail blocks) and an unstable one growing by ~1e7 over
/// N = 4000 (several tail blocks), and a coupled two-input, two-output plant at N = 4000 (tail
/// transforms and end cuts over several input channels). No N x N matrix is built; agreement
/// to 1e-9 relative.
#[test]
fn fft_kernel_long_horizons_agree_with_state_space() {
    let fast = DiscretePlant::new(
        Mat::from_fn(2, 2, |i, j| [[0.3, 0.5], [0.0, -0.2]][i][j]),
        Mat::from_fn(2, 1, |i, _| [1.0, 0.7][i]),
        Mat::from_fn(1, 2, |_, j| [1.0, 0.4][j]),
        Mat::zeros(1, 1),
        0.05,
    )
    .unwrap();
    let growing = DiscretePlant::new(
        Mat::from_fn(2, 2, |i, j| [[1.004, 0.1], [0.0, 0.5]][i][j]),
        Mat::from_fn(2, 1, |i, _| [0.5, 1.0][i]),
        Mat::from_fn(1, 2, |_, j| [1.0, 1.0][j]),
        Mat::from_fn(1, 1, |_, _| 0.5),
        0.05,
    )
    .unwrap();
    // Tail transforms over several input channels, the second reference much larger than the
    // first.
    let mimo = coupled_mimo();
    for (name, plant, n, k2) in [
        ("e3", e3(20_000), 20_000, 0.2),
        ("fast", fast, 4000, 0.2),
        ("growing", growing, 4000, 0.0),
        ("mimo", mimo, 4000, 0.2),
    ] {
        let m = plant.n_outputs();
        let gains = Gains::scalars(0.3, 0.1, k2, 0.0);
        let law = Law::Fast.normalise(&gains, m, m).unwrap();
        let op = Operator::new_structured(&plant, n, Lead::Auto, &law.k2).unwrap();
        let yd = Mat::from_fn(n, m, |i, a| {
            (1.0 + 9.0 * a as f64) * ((10.0 + 7.0 * a as f64) * i as f64 / n as f64).sin()
        });
        let settings = record_all(4);
        let jobs: Vec<JobInput<'_>> = (0..2)
            .map(|k| JobInput {
                reference: yd.as_ref(),
                initial_input: None,
                x0: None,
                law: &law,
                settings: &settings,
                seed: k,
            })
            .collect();
        // T and S by block forward substitution (O(N^2), once per operator): not timed.
        let _ = op.t_blocks();
        let t0 = std::time::Instant::now();
        let mut fft = FftConvolution::new(&op);
        let partition = fft.partition();
        let a = run_batch_with_kernel(&op, &jobs, &mut fft, Par::Seq);
        let elapsed = t0.elapsed();
        let b = run_with(Kernel::StateSpace, &op, &jobs);
        assert!(!op.dense_built(), "{name}: no N x N matrix was built");
        let mut worst = 0.0_f64;
        for (x, y) in a.iter().zip(&b) {
            let (mut se, mut su) = (1e-300_f64, 1e-300_f64);
            for (s, t) in x.signals.iter().zip(&y.signals) {
                se = se.max(max_abs(&t.e));
                su = su.max(max_abs(&t.u));
                let d = (max_abs(&(&s.e - &t.e)) / se).max(max_abs(&(&s.u - &t.u)) / su);
                worst = worst.max(d);
            }
        }
        eprintln!(
            "{name}: N = {n}, (H, B) = {partition:?}, columns (direct, transforms) = {:?}, \
             end cuts {}, 2 jobs x 4 trials in {elapsed:?}, fft vs state-space {worst:e}",
            fft.columns_run(),
            fft.end_cuts_run()
        );
        assert!(worst < 1e-9, "{name}: fft vs state-space {worst:e}");
    }
}

fn scaled(g: &Gain, s: f64) -> Gain {
    match g {
        Gain::Scalar(x) => Gain::Scalar(s * x),
        Gain::Matrix(m) => Gain::Matrix(Mat::from_fn(m.nrows(), m.ncols(), |i, j| s * m[(i, j)])),
    }
}

/// Runs a random case's batch of 1-45 deterministic jobs (gains, x0 and initial input varied per
/// job; settings varied per case: every norm kind incl. Lp(3.5) and lambda, early stops at a
/// tolerance or a divergence threshold, both e0 conventions) on the lane path and on the
/// job-major path of the same kernel; every field of every outcome must be identical (compared
/// by `Debug`, which tells -0 from 0 and prints every f64 exactly, and curves/signals by bits).
/// Returns the number of jobs compared (0: case skipped).
fn lane_path_equals_job_major(seed: u64) -> usize {
    let case = random_case(seed);
    let mut rng = Rng::new(seed ^ 0x5EED);
    let (m, r) = (case.plant.n_outputs(), case.plant.n_inputs());
    let n_jobs = 1 + rng.below(45);
    let laws: Vec<NormalisedLaw> = (0..n_jobs)
        .map(|j| {
            let s = 1.0 + 0.07 * j as f64 - 0.02 * (j % 5) as f64;
            let gains = Gains {
                lp1: scaled(&case.gains.lp1, s),
                ld1: scaled(&case.gains.ld1, 2.0 - s),
                lp2: case.gains.lp2.clone(),
                ld2: case.gains.ld2.clone(),
            };
            case.law.normalise(&gains, m, r).unwrap()
        })
        .collect();
    let op = match Operator::new_structured(
        &case.plant,
        case.n_samples,
        Lead::Fixed(case.lead),
        &laws[0].k2,
    ) {
        Ok(op) => op,
        Err(CoreError::SingularFeedthrough { .. }) => return 0,
        Err(e) => panic!("unexpected error {e}"),
    };
    let trials = 8 + rng.below(12);
    let mut settings = record_all(trials);
    match seed % 4 {
        0 => {}
        1 => {
            settings.recorded_norms = vec![Norm::Lp(1.0), Norm::Lp(2.0), Norm::Sup];
            settings.record_signals_trials = vec![1, 3];
        }
        2 => {
            settings.recorded_norms =
                vec![Norm::Lp(2.0), Norm::Lambda(0.5), Norm::Lp(f64::INFINITY)];
            settings.e0 = E0Convention::Zero;
        }
        _ => {
            settings.recorded_norms = vec![Norm::Sup, Norm::Lp(1.0)];
            settings.tolerance_norm = Norm::Lp(2.0);
            settings.record_signals_trials = vec![2];
        }
    }
    if seed % 3 == 1 {
        // Early stops: some jobs reach the tolerance or diverge, others run on.
        settings.stop_at_tolerance = true;
        settings.tolerance = 0.05 * rng.uniform(0.0, 1.0);
        settings.divergence_threshold = 10.0;
    }
    // Every fifth case gives the odd jobs settings of their own (another tolerance): blocks
    // whose jobs differ in settings are booked job by job.
    let mut other = settings.clone();
    other.tolerance *= 0.5;
    let mixed = seed % 5 == 4;
    let x0s: Vec<Vec<f64>> = (0..n_jobs)
        .map(|j| case.x0.iter().map(|x| x * (0.3 * j as f64 - 1.0)).collect())
        .collect();
    let jobs: Vec<JobInput<'_>> = (0..n_jobs)
        .map(|j| JobInput {
            reference: case.reference.as_ref(),
            initial_input: (j % 3 != 0).then(|| case.initial_input.as_ref()),
            x0: (j % 4 != 1).then(|| &x0s[j][..]),
            law: &laws[j],
            settings: if mixed && j % 2 == 1 {
                &other
            } else {
                &settings
            },
            seed: j as u64,
        })
        .collect();
    let lanes = run_with(Kernel::StateSpace, &op, &jobs);
    let mut job_major = PassesOnly(StateSpaceLanes::new(&op));
    let reference = run_batch_with_kernel(&op, &jobs, &mut job_major, Par::Seq);
    for (j, (a, b)) in lanes.iter().zip(&reference).enumerate() {
        assert_eq!(
            fingerprint(a),
            fingerprint(b),
            "seed {seed}, job {j} of {n_jobs}: curves or signals differ"
        );
        assert_eq!(
            format!("{a:?}"),
            format!("{b:?}"),
            "seed {seed}, job {j} of {n_jobs}"
        );
    }
    n_jobs
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    /// The runner's lane path (deterministic jobs kept in SIMD lanes for all trials) gives the
    /// job-major path's outcomes bit for bit: random SISO/MIMO plants, leads 0-2, all four
    /// laws, 1-45 jobs (full and tail blocks), every norm kind, early stops.
    #[test]
    fn lane_path_is_bit_identical_to_job_major(seed in any::<u64>()) {
        lane_path_equals_job_major(seed);
    }
}

/// The same on fixed seeds, with a count of what was compared (so the test cannot pass by
/// skipping every case).
#[test]
fn lane_path_is_bit_identical_on_fixed_seeds() {
    let compared: usize = (0..40).map(lane_path_equals_job_major).sum();
    eprintln!("jobs compared: {compared}");
    assert!(compared > 300, "only {compared} jobs compared");
}

/// `plant` with two states added: an uncontrollable one (no input reaches it, the output sees
/// it) at index `at`, and an unobservable one (driven by the input and by state 0, seen by no
/// output) last.
fn padded(plant: &DiscretePlant, at: usize) -> DiscretePlant {
    let (n, m, r) = (plant.n_states(), plant.n_outputs(), plant.n_inputs());
    // Old state k sits at new index idx(k); the uncontrollable state at `at`, the unobservable at n + 1.
    let idx = |k: usize| if k < at { k } else { k + 1 };
    let (unc, unobs) = (at, n + 1);
    let a = Mat::from_fn(n + 2, n + 2, |i, j| {
        let old = |x: usize| (0..n).find(|&k| idx(k) == x);
        match (old(i), old(j)) {
            (Some(oi), Some(oj)) => plant.a()[(oi, oj)],
            // The uncontrollable state decays and drives old state 0; only itself drives it.
            (None, None) if i == unc && j == unc => 0.7,
            (Some(0), None) if j == unc => 0.4,
            // The unobservable state is driven by old state 0 and by itself, drives nothing else.
            (None, Some(0)) if i == unobs => 0.3,
            (None, None) if i == unobs && j == unobs => -0.5,
            _ => 0.0,
        }
    });
    let b = Mat::from_fn(n + 2, r, |i, k| match (0..n).find(|&o| idx(o) == i) {
        Some(o) => plant.b()[(o, k)],
        None if i == unobs => 1.0 + k as f64,
        None => 0.0,
    });
    let c = Mat::from_fn(m, n + 2, |l, j| match (0..n).find(|&o| idx(o) == j) {
        Some(o) => plant.c()[(l, o)],
        None if j == unc => 2.0,
        None => 0.0,
    });
    DiscretePlant::new(a, b, c, plant.d().to_owned(), plant.dt()).unwrap()
}

/// Bits of every number of an outcome with -0 read as +0 (the one thing a dropped state's
/// `coefficient * 0` can change).
fn fingerprint_up_to_zero_sign(o: &JobOutcome) -> Vec<u64> {
    let mut o = o.clone();
    let plus = |x: &mut f64| *x += 0.0;
    o.curves.iter_mut().flatten().for_each(plus);
    for s in &mut o.signals {
        for m in [&mut s.e, &mut s.u, &mut s.y] {
            for j in 0..m.ncols() {
                for i in 0..m.nrows() {
                    m[(i, j)] += 0.0;
                }
            }
        }
    }
    fingerprint(&o)
}

/// The state-space kernel runs on the structural states only: a plant padded with an
/// uncontrollable and an unobservable state gives the unpadded plant's outcomes (x0 = 0 on the
/// padding, so the free responses are the same) on both runner paths, and the padding is what
/// `structural_states` drops.
#[test]
fn structurally_dropped_states_change_no_result() {
    let mut compared = 0;
    for seed in 0..24u64 {
        let case = random_case(seed);
        let n = case.plant.n_states();
        let at = (seed as usize) % (n + 1);
        let big = padded(&case.plant, at);
        let expect: Vec<usize> = (0..n).map(|k| if k < at { k } else { k + 1 }).collect();
        assert_eq!(big.structural_states(), expect, "seed {seed}");
        let (m, r) = (case.plant.n_outputs(), case.plant.n_inputs());
        let law = case.law.normalise(&case.gains, m, r).unwrap();
        let lead = Lead::Fixed(case.lead);
        let (op, op_big) = match (
            Operator::new_structured(&case.plant, case.n_samples, lead, &law.k2),
            Operator::new_structured(&big, case.n_samples, lead, &law.k2),
        ) {
            (Ok(a), Ok(b)) => (a, b),
            (Err(CoreError::SingularFeedthrough { .. }), _) => continue,
            (a, b) => panic!("seed {seed}: {:?} / {:?}", a.err(), b.err()),
        };
        let mut settings = record_all(10);
        settings.record_signals_trials = vec![1, 4, 10];
        let x0_big: Vec<f64> = (0..n + 2)
            .map(|i| match (0..n).find(|&k| expect[k] == i) {
                Some(k) => case.x0[k],
                None => 0.0,
            })
            .collect();
        fn job<'a>(
            case: &'a Case,
            law: &'a NormalisedLaw,
            settings: &'a RunSettings,
            x0: &'a [f64],
        ) -> JobInput<'a> {
            JobInput {
                reference: case.reference.as_ref(),
                initial_input: Some(case.initial_input.as_ref()),
                x0: Some(x0),
                law,
                settings,
                seed: 5,
            }
        }
        let job = |x0| job(&case, &law, &settings, x0);
        let small = run_with(Kernel::StateSpace, &op, &[job(&case.x0)]);
        let padded_run = run_with(Kernel::StateSpace, &op_big, &[job(&x0_big)]);
        let mut job_major = PassesOnly(StateSpaceLanes::new(&op_big));
        let padded_job_major =
            run_batch_with_kernel(&op_big, &[job(&x0_big)], &mut job_major, Par::Seq);
        let want = fingerprint_up_to_zero_sign(&small[0]);
        assert!(want.len() > 30);
        assert_eq!(
            fingerprint_up_to_zero_sign(&padded_run[0]),
            want,
            "seed {seed}: lane path"
        );
        assert_eq!(
            fingerprint_up_to_zero_sign(&padded_job_major[0]),
            want,
            "seed {seed}: job-major path"
        );
        // And independently of the state-space code: the dense kernel on the padded plant.
        let dense = run_with(Kernel::DenseLifted, &op_big, &[job(&x0_big)]);
        for (c_ss, c_dense) in padded_run[0].curves.iter().zip(&dense[0].curves) {
            let first = c_dense[0].abs().max(1e-300);
            for (a, b) in c_ss.iter().zip(c_dense) {
                if a.is_finite() || b.is_finite() {
                    let scale = first.max(b.abs());
                    assert!(
                        (a - b).abs() <= 1e-9 * scale,
                        "seed {seed}: {a} vs dense {b}"
                    );
                }
            }
        }
        compared += 1;
    }
    assert!(compared >= 12, "only {compared} cases compared");
}

/// E3's second state is uncontrollable (its row of Bd is exactly 0 after the ZOH), so the
/// state-space kernel runs E3 as a first-order recursion.
#[test]
fn e3_runs_on_one_structural_state() {
    assert_eq!(e3(201).structural_states(), vec![0]);
    // A generic (dense) plant keeps every state.
    assert_eq!(
        random_case(3).plant.structural_states().len(),
        random_case(3).plant.n_states()
    );
}

/// A plant whose input reaches no state (B = 0: only the feed-through acts) runs on zero
/// structural states and still agrees with the dense kernel on every trial.
#[test]
fn a_plant_no_input_reaches_runs_on_no_state() {
    let n = 40;
    let plant = DiscretePlant::from_rows(
        &[vec![0.5, 0.1], vec![0.0, -0.3]],
        &[vec![0.0], vec![0.0]],
        &[vec![1.0, 2.0]],
        &[vec![0.8]],
        0.05,
    )
    .unwrap();
    assert!(plant.structural_states().is_empty());
    let gains = Gains {
        lp1: Gain::Scalar(0.5),
        ld1: Gain::Scalar(0.1),
        lp2: Gain::Scalar(0.2),
        ld2: Gain::Scalar(0.05),
    };
    let law = Law::Fast.normalise(&gains, 1, 1).unwrap();
    let op = Operator::new_structured(&plant, n, Lead::Auto, &law.k2).unwrap();
    let settings = record_all(12);
    let yd = Mat::from_fn(n, 1, |i, _| (0.3 * i as f64).sin());
    let x0 = [0.2, -0.1];
    let job = JobInput {
        reference: yd.as_ref(),
        initial_input: None,
        x0: Some(&x0),
        law: &law,
        settings: &settings,
        seed: 1,
    };
    let ss = run_with(Kernel::StateSpace, &op, std::slice::from_ref(&job));
    let dense = run_with(Kernel::DenseLifted, &op, &[job]);
    assert_eq!(ss[0].kernel, Kernel::StateSpace.name());
    for (c_ss, c_dense) in ss[0].curves.iter().zip(&dense[0].curves) {
        for (a, b) in c_ss.iter().zip(c_dense) {
            let scale = b.abs().max(c_dense[0].abs());
            assert!((a - b).abs() <= 1e-9 * scale, "{a} vs dense {b}");
        }
    }
    assert_eq!(ss[0].trials_run, 12);
}

/// Inputs that end on a zero crossing (or decay in their last samples) get an end cut: their
/// last samples are convolved with the tail lags directly and the rest by long blocks, where
/// the inputs' block rule alone (the right-hand running maximum dropping to ~1e-16 at the end)
/// admits no block, and the column was summed directly (N^2 / 2 products). One trial pass of E3
/// (K2 = 0.2, N = 4000) on the FFT kernel as chosen, against the state-space kernel's pass on
/// the same operator: 1e-9 relative, every column by transforms, every one with an end cut.
#[test]
fn fft_inputs_ending_on_a_zero_crossing_get_an_end_cut() {
    let n = 4000;
    let k2 = Mat::from_fn(1, 1, |_, _| 0.2);
    let op = Operator::new_structured(&e3(n), n, Lead::Auto, &k2).unwrap();
    let last = (n - 1) as f64;
    // sin(k pi i / (N - 1)) is ~1e-16 at i = N - 1; the third decays over its last 40 samples.
    let w = Mat::from_fn(n, 3, |i, j| {
        let x = i as f64 / last;
        match j {
            0 => (3.0 * std::f64::consts::PI * x).sin(),
            1 => (7.0 * std::f64::consts::PI * x).sin() * (1.0 + x),
            _ => (20.0 * x).cos() * (-((i as f64 - last + 40.0).max(0.0)) / 2.0).exp(),
        }
    });
    let sr = Mat::from_fn(n, 3, |i, j| (0.01 * (i + 5 * j) as f64).cos());
    let fft = fft_pass_against_state_space(&op, w.as_ref(), sr.as_ref());
    assert_eq!(fft.columns_run(), (0, 3), "every column by transforms");
    assert_eq!(fft.end_cuts_run(), 3, "every column with an end cut");
}

/// One closed-loop pass of the columns `w` (with `sr`) on the FFT kernel as chosen for `op`,
/// against the state-space kernel's pass: every column within 1e-9 relative. Returns the FFT
/// kernel, for its counts of columns and end cuts.
fn fft_pass_against_state_space(
    op: &Operator,
    w: MatRef<'_, f64>,
    sr: MatRef<'_, f64>,
) -> FftConvolution {
    let (rows, cols) = (w.nrows(), w.ncols());
    let mut fft = FftConvolution::new(op);
    let mut e_fft = Mat::<f64>::zeros(rows, cols);
    let t0 = std::time::Instant::now();
    fft.closed_loop(op, w, sr, e_fft.as_mut(), Par::Seq);
    let elapsed = t0.elapsed();
    let mut ss = Kernel::StateSpace.instantiate(op);
    let mut e_ss = Mat::<f64>::zeros(rows, cols);
    ss.closed_loop(op, w, sr, e_ss.as_mut(), Par::Seq);
    for c in 0..cols {
        let scale = (0..rows).fold(0.0_f64, |a, i| a.max(e_ss[(i, c)].abs()));
        let diff = (0..rows).fold(0.0_f64, |a, i| a.max((e_fft[(i, c)] - e_ss[(i, c)]).abs()));
        eprintln!("column {c}: fft vs state-space {:e}", diff / scale);
        assert!(diff / scale < 1e-9, "column {c}: {:e}", diff / scale);
    }
    eprintln!(
        "partition {:?}, columns (direct, transforms) {:?}, end cuts {}, pass in {elapsed:?}",
        fft.partition(),
        fft.columns_run(),
        fft.end_cuts_run()
    );
    fft
}

/// The end cut on a plant with two inputs, where only the second input of a column crosses zero
/// at its end (the first ends on its largest samples, which admits no cut by itself): one trial
/// pass of the coupled MIMO plant (K2 = 0.2 I, N = 4000) on the FFT kernel as chosen, against
/// the state-space kernel's pass; 1e-9 relative, every column by transforms with an end cut.
#[test]
fn fft_end_cut_follows_the_input_channel_that_crosses_zero() {
    let n = 4000;
    let k2 = Mat::from_fn(2, 2, |i, j| if i == j { 0.2 } else { 0.0 });
    let op = Operator::new_structured(&e3_mimo(n), n, Lead::Auto, &k2).unwrap();
    let last = (n - 1) as f64;
    // Sample-major channels: row 2 i + k is input k at sample i. Input 0 rises to its end;
    // input 1 is sin(k pi i / (N - 1)), ~1e-16 at i = N - 1.
    let w = Mat::from_fn(2 * n, 3, |row, j| {
        let (i, k) = (row / 2, row % 2);
        let x = i as f64 / last;
        if k == 0 {
            (1.0 + x) * (1.0 + 0.1 * j as f64)
        } else {
            ((3 + 2 * j) as f64 * std::f64::consts::PI * x).sin()
        }
    });
    let sr = Mat::from_fn(2 * n, 3, |i, j| (0.01 * (i + 5 * j) as f64).cos());
    let fft = fft_pass_against_state_space(&op, w.as_ref(), sr.as_ref());
    assert_eq!(fft.columns_run(), (0, 3), "every column by transforms");
    assert_eq!(fft.end_cuts_run(), 3, "every column with an end cut");
}
