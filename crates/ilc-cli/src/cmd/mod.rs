//! One module per subcommand; each exposes `Args` (clap) and `run(Args) -> anyhow::Result<Exit>`.

pub mod check;
pub mod collect;
pub mod plan;
pub mod run;
pub mod slurm;
pub mod status;
pub mod summary;
