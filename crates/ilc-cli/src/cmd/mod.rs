//! One module per subcommand; each exposes `Args` (clap) and `run(Args) -> anyhow::Result<Exit>`.

pub mod check;
pub mod collect;
pub mod plan;
pub mod run;
pub mod slurm;
pub mod status;
pub mod summary;

/// Most worker threads `--threads` accepts. Every thread costs about 250 KiB before it runs a
/// job and the pool starts them all up front, so a mistyped count (`--threads 100000`) would
/// exhaust memory and be killed instead of failing with a message.
pub const MAX_THREADS: usize = 1024;

/// Checks a `--threads` value: at least 1 and at most [`MAX_THREADS`].
pub fn check_threads(threads: Option<usize>) -> Result<(), crate::exit::UsageError> {
    match threads {
        Some(0) => Err(crate::exit::UsageError(
            "--threads must be at least 1".into(),
        )),
        Some(n) if n > MAX_THREADS => Err(crate::exit::UsageError(format!(
            "--threads {n} is more than the {MAX_THREADS} worker threads ilc-sweep starts; give at most {MAX_THREADS} (the default is one per core)"
        ))),
        _ => Ok(()),
    }
}
