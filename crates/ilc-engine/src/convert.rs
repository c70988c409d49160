//! Conversion of a planned [`ilc_study::Job`] into the inputs of ilc-core: the discrete plant,
//! the normalised law, the run settings, the reference samples and the initial input.
//!
//! Everything here is a pure function of the job, so two runs (any thread count, any shard
//! split) hand ilc-core bit-identical inputs.

use faer::Mat;
use ilc_core::{
    ContinuousPlant, CoreError, DiscretePlant, E0Convention, Gain, Gains, Law, Lead, Norm,
    NormalisedLaw, Operator, Perturbation, RunSettings,
};
use ilc_study::{InitialInput, Job, LawKind, Matrix, PNorm, PlantModel, Record};

/// Why a job could not be handed to ilc-core (it becomes a row with `termination = invalid_input`).
#[derive(Debug, Clone, thiserror::Error)]
pub enum ConvertError {
    /// ilc-core rejected the plant, the discretisation or the gains.
    #[error("{0}")]
    Core(#[from] CoreError),
    /// The reference could not be sampled on the job's grid.
    #[error("reference: {0}")]
    Reference(String),
    /// The initial input does not fit the plant.
    #[error("initial input has {got} values, but the plant has {inputs} inputs")]
    InitialInput {
        /// Values given.
        got: usize,
        /// Plant inputs.
        inputs: usize,
    },
    /// A discrete or Markov plant's own step differs from the job's dt.
    #[error("the plant has its own dt = {plant_dt} but the job samples at dt = {job_dt}")]
    DtMismatch {
        /// The plant's dt.
        plant_dt: f64,
        /// The job's dt.
        job_dt: f64,
    },
}

fn rows(m: &Matrix) -> Vec<Vec<f64>> {
    (0..m.rows)
        .map(|i| (0..m.cols).map(|j| m.get(i, j)).collect())
        .collect()
}

/// What ilc-core builds a job's operator from.
#[derive(Debug, Clone)]
pub enum CorePlant {
    /// A discrete state-space plant (the ZOH of a continuous model, or discrete as given).
    StateSpace(DiscretePlant),
    /// Markov parameters h_0..h_(N-1) of the job's N samples, stacked (N m x r).
    Markov {
        /// The stacked blocks.
        blocks: Mat<f64>,
        /// Outputs m.
        outputs: usize,
        /// Sampling step.
        dt: f64,
    },
}

impl CorePlant {
    /// Outputs m.
    pub fn n_outputs(&self) -> usize {
        match self {
            CorePlant::StateSpace(p) => p.n_outputs(),
            CorePlant::Markov { outputs, .. } => *outputs,
        }
    }
    /// Inputs r.
    pub fn n_inputs(&self) -> usize {
        match self {
            CorePlant::StateSpace(p) => p.n_inputs(),
            CorePlant::Markov { blocks, .. } => blocks.ncols(),
        }
    }
    /// The state-space model, if there is one.
    pub fn state_space(&self) -> Option<&DiscretePlant> {
        match self {
            CorePlant::StateSpace(p) => Some(p),
            CorePlant::Markov { .. } => None,
        }
    }
    /// The operator on `n_samples` samples; with `dense`, its N x N matrices built up front
    /// (for the dense kernel, and so that the cache counts their bytes).
    pub fn operator(
        &self,
        n_samples: usize,
        lead: Lead,
        k2: &Mat<f64>,
        dense: bool,
    ) -> Result<Operator, CoreError> {
        match self {
            CorePlant::StateSpace(p) if dense => Operator::new(p, n_samples, lead, k2),
            CorePlant::StateSpace(p) => Operator::new_structured(p, n_samples, lead, k2),
            CorePlant::Markov {
                blocks,
                outputs,
                dt,
            } => {
                let op =
                    Operator::from_markov(blocks.as_ref(), *outputs, *dt, n_samples, lead, k2)?;
                if dense {
                    op.build_dense();
                }
                Ok(op)
            }
        }
    }
}

/// The plant a job runs on: the discrete state-space model (ZOH with the job's dt for
/// continuous models), or the first N Markov parameters of a Markov plant.
pub fn core_plant(job: &Job) -> Result<CorePlant, ConvertError> {
    let dt = job.sampling.dt;
    let same_dt = |plant_dt: f64| {
        if (plant_dt - dt).abs() > 1e-12 * dt.abs().max(plant_dt) {
            Err(ConvertError::DtMismatch {
                plant_dt,
                job_dt: dt,
            })
        } else {
            Ok(())
        }
    };
    match &job.plant.model {
        PlantModel::Continuous(ss) => {
            let p =
                ContinuousPlant::from_rows(&rows(&ss.a), &rows(&ss.b), &rows(&ss.c), &rows(&ss.d))?;
            Ok(CorePlant::StateSpace(p.zoh(dt)?))
        }
        PlantModel::Discrete { ss, dt: plant_dt } => {
            same_dt(*plant_dt)?;
            Ok(CorePlant::StateSpace(DiscretePlant::from_rows(
                &rows(&ss.a),
                &rows(&ss.b),
                &rows(&ss.c),
                &rows(&ss.d),
                *plant_dt,
            )?))
        }
        PlantModel::Markov(mk) => {
            same_dt(mk.dt)?;
            let (m, r) = (mk.outputs, mk.inputs());
            // Validation keeps N within the parameters given; ilc-core checks it again.
            let rows_needed = (job.sampling.n_samples * m).min(mk.blocks.rows);
            Ok(CorePlant::Markov {
                blocks: Mat::from_fn(rows_needed, r, |i, j| mk.blocks.get(i, j)),
                outputs: m,
                dt: mk.dt,
            })
        }
    }
}

/// The ilc-core law of a study law.
pub fn law(kind: LawKind) -> Law {
    match kind {
        LawKind::Fast => Law::Fast,
        LawKind::OpenLoopDifference => Law::OpenLoopDifference,
        LawKind::PType => Law::PType,
        LawKind::PdType => Law::PdType,
    }
}

/// The normalised law of a job for a plant with `m` outputs and `r` inputs.
///
/// PD-type gains `lp`, `ld` map onto ilc-core's Lp1 and Ld1 slots (its PD convention).
pub fn normalised_law(job: &Job, m: usize, r: usize) -> Result<NormalisedLaw, ConvertError> {
    let g = &job.gains;
    let s = |v: Option<f64>| Gain::Scalar(v.unwrap_or(0.0));
    let gains = match job.law {
        LawKind::PdType => Gains {
            lp1: s(g.lp),
            ld1: s(g.ld),
            lp2: Gain::Scalar(0.0),
            ld2: Gain::Scalar(0.0),
        },
        _ => Gains {
            lp1: s(g.lp1),
            ld1: s(g.ld1),
            lp2: s(g.lp2),
            ld2: s(g.ld2),
        },
    };
    Ok(law(job.law).normalise(&gains, m, r)?)
}

fn norm(p: PNorm) -> Norm {
    match p {
        PNorm::P(p) => Norm::Lp(p),
        PNorm::Inf => Norm::Sup,
    }
}

/// The norms a job records, in table-column order: the p norms, then the lambda norms.
pub fn recorded_norms(run: &ilc_study::RunSettings) -> Vec<Norm> {
    run.norms
        .iter()
        .map(|&p| norm(p))
        .chain(run.lambdas.iter().map(|&l| Norm::Lambda(l)))
        .collect()
}

/// The ilc-core run settings of a job (`record` decides whether signals are kept).
pub fn run_settings(job: &Job, record: Record, signal_trials: &[u32]) -> RunSettings {
    let run = &job.run;
    RunSettings {
        max_trials: run.max_trials as usize,
        tolerance: run.tolerance,
        tolerance_norm: norm(run.tolerance_norm),
        stop_at_tolerance: run.stop_on_tolerance,
        divergence_threshold: run.divergence,
        recorded_norms: recorded_norms(run),
        e0: match run.e0 {
            ilc_study::E0Convention::E1 => E0Convention::RepeatFirst,
            ilc_study::E0Convention::Zero => E0Convention::Zero,
        },
        record_signals_trials: if record == Record::Signals {
            signal_trials.iter().map(|&t| t as usize).collect()
        } else {
            Vec::new()
        },
        perturbation: Perturbation {
            x0_sigma: job.perturbation.x0_sigma,
            noise_sigma: job.perturbation.noise_sigma,
        },
        continuous_integrals: false,
    }
}

/// The lead of a job.
pub fn lead(job: &Job) -> Lead {
    match job.run.lead {
        ilc_study::Lead::Auto => Lead::Auto,
        ilc_study::Lead::Samples(n) => Lead::Fixed(n as usize),
    }
}

/// The reference samples of a job as an N x m matrix.
pub fn reference(job: &Job, m: usize) -> Result<Mat<f64>, ConvertError> {
    let n = job.sampling.n_samples;
    let cols = job
        .reference
        .sample(job.sampling.dt, n, m)
        .map_err(|e| ConvertError::Reference(e.to_string()))?;
    Ok(Mat::from_fn(n, m, |i, j| cols[j][i]))
}

/// The initial input u_1 of a job as an N x r matrix (`None` when it is zero).
pub fn initial_input(job: &Job, r: usize) -> Result<Option<Mat<f64>>, ConvertError> {
    let n = job.sampling.n_samples;
    match &job.run.initial_input {
        InitialInput::Constant(c) if *c == 0.0 => Ok(None),
        InitialInput::Constant(c) => Ok(Some(Mat::from_fn(n, r, |_, _| *c))),
        InitialInput::PerInput(v) => {
            if v.len() != r {
                return Err(ConvertError::InitialInput {
                    got: v.len(),
                    inputs: r,
                });
            }
            Ok(Some(Mat::from_fn(n, r, |_, j| v[j])))
        }
    }
}
