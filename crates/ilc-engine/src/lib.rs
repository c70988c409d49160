//! ilc-engine: runs a planned study's jobs on all cores.
//!
//! The [`Executor`] pulls jobs from the planner's lazy stream in bounded chunks, groups the
//! jobs of a chunk that share a lifted operator (plant point, dt, N, lead, K2) into batches,
//! caches operators under a memory cap ([`OperatorCache`]), and advances each batch's trials
//! together with one `Par::Seq` GEMM per trial (ilc-core's batched runner), rayon across
//! batches. Results reach the caller as [`Event`]s in plan order through a bounded channel,
//! so memory stays flat whatever the study size. A job that cannot run is reported as a
//! result saying why, never as a panic.
//!
//! ```
//! use std::path::Path;
//! use std::sync::atomic::AtomicBool;
//! use ilc_engine::{EngineOptions, Event, Executor};
//! use ilc_study::Study;
//!
//! let text = r#"
//! [study]
//! name = "doc"
//! [sampling]
//! dt = 0.01
//! horizon = 2.0
//! [[plants]]
//! name = "e3"
//! kind = "continuous"
//! A = [[-2, 3], [0, 1]]
//! B = [[1], [0]]
//! C = [[2, 0]]
//! D = [[1]]
//! [[references]]
//! name = "sine"
//! kind = "sine"
//! amplitude = 1
//! frequency = "5 rad/s"
//! [[laws]]
//! law = "p-type"
//! gains.lp1 = { linspace = [0.1, 0.5, 5] }
//! "#;
//! let study = Study::from_toml(text, Path::new("doc.toml"), Path::new(".")).unwrap();
//! let exec = Executor::new(&study, EngineOptions { threads: 2, ..EngineOptions::default() }).unwrap();
//! let mut finals = Vec::new();
//! let stats = exec
//!     .run(study.jobs(), |_| false, &AtomicBool::new(false), |ev| {
//!         if let Event::JobDone(r) = ev {
//!             finals.push(r.outcome.final_norms[1]); // the L2 error of the last trial
//!         }
//!         Ok::<(), ()>(())
//!     })
//!     .unwrap();
//! assert_eq!(stats.jobs, 5);
//! assert!(finals.iter().all(|e| e.is_finite()));
//! ```

pub mod cache;
pub mod convert;
pub mod estimate;
pub mod executor;

pub use cache::{OperatorCache, OperatorKey};
pub use convert::ConvertError;
pub use estimate::{job_work, plan_estimate, PlanEstimate};
pub use executor::{Chunks, EngineError, EngineOptions, Event, Executor, JobResult, RunStats};
