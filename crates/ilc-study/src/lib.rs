//! Study files for ilc-sweep: a TOML study is parsed into a raw serde spec, validated into a
//! resolved [`Study`] (every problem reported as `file:line:col: field.path: message`), and
//! expanded lazily into [`Job`]s with stable content keys ([`JobKey`]) that shard by
//! `key mod n` ([`Shard`]).
//!
//! The schema is documented in `studies/README.md`. This crate does no simulation: plants
//! stay plain row-major matrices ([`Matrix`]) for the engine to hand to ilc-core.
//!
//! ```
//! use std::path::Path;
//! use ilc_study::{Shard, Study};
//!
//! let text = r#"
//! [study]
//! name = "doc"
//!
//! [sampling]
//! dt = 0.01
//! horizon = 2.0
//!
//! [[plants]]
//! name = "regular"
//! kind = "continuous"
//! A = [[-2, 3], [0, 1]]
//! B = [[1], [0]]
//! C = [[2, 0]]
//! D = [[1]]
//!
//! [[references]]
//! name = "sine"
//! kind = "sine"
//! amplitude = 1
//! frequency = "5 rad/s"
//!
//! [[laws]]
//! law = "p-type"
//! gains.lp1 = { linspace = [0.1, 0.5, 5] }
//! "#;
//! let study = Study::from_toml(text, Path::new("doc.toml"), Path::new(".")).unwrap();
//! assert_eq!(study.job_count().unwrap(), 5);
//! let jobs: Vec<_> = study.jobs().collect();
//! assert_eq!(jobs[0].sampling.n_samples, 201); // N = T/dt + 1, t_0 = 0
//! assert_eq!(jobs[4].gains.lp1, Some(0.5));
//!
//! // shards partition the plan
//! let halves: usize = (0..2).map(|i| study.jobs_in(Shard::new(i, 2).unwrap()).count()).sum();
//! assert_eq!(halves, 5);
//!
//! // errors name the file, line, column and field
//! let bad = text.replace("horizon = 2.0", "horizon = 2.005");
//! let err = Study::from_toml(&bad, Path::new("doc.toml"), Path::new(".")).unwrap_err();
//! assert!(err.to_string().starts_with("doc.toml:7:11: sampling.horizon: horizon 2.005 s is not a whole number"));
//! ```

#![warn(missing_docs)]

pub mod constraint;
mod data;
pub mod error;
pub mod grid;
pub mod key;
pub mod law;
pub mod path;
pub mod plan;
pub mod plant;
mod raw;
pub mod reference;
pub mod settings;
pub mod shard;
pub mod source;
pub mod study;
mod suggest;
mod validate;

pub use error::{CountOverflow, Diagnostic, SampleError, ShardError, StudyError};
pub use grid::Grid;
pub use key::{JobKey, SEMANTICS_VERSION};
pub use law::{GainName, Gains, LawKind, LawSpec};
pub use path::FieldPath;
pub use plan::{EstimateBasis, Job, Jobs, PlanSummary};
pub use plant::{
    MarkovModel, Matrix, PlantKind, PlantModel, PlantPoint, PlantSpec, Sampling, StateSpace,
};
pub use reference::{Reference, Signal};
pub use settings::{
    E0Convention, InitialInput, Kernel, Lead, OutputSettings, PNorm, Perturbation, Record,
    RunSettings,
};
pub use shard::{Shard, ShardSpec};
pub use study::Study;
