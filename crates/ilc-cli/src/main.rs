//! `ilc-sweep`: the command-line front end of the ILC parameter-sweep engine.
//!
//! Each subcommand lives in its own module under `cmd/` and is a short function wiring the
//! library crates together; exit codes are documented in [`exit`].

mod cmd;
mod exit;
mod records;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::exit::{classify, Exit};

/// mimalloc instead of the system allocator: per-job records and the commit's buffers are many
/// short-lived allocations (malloc and free were ~10% of bench-e3's CPU and ~35% of a
/// million-job summary sweep's with glibc; see benches/README.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc 3's `mimalloc.h` (the sys crate names the options of
/// mimalloc 2, where this one is also number 15).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Memory a run frees is kept for reuse instead of being returned to the OS: a run frees and
/// reallocates the same few tens of MB chunk after chunk (jobs, results, a commit's buffers), and
/// mimalloc's purges (about 90 MB per bench-e3 run) made the kernel zero every page again on its
/// next use. The resident size stays at the run's peak, which the chunked pipeline bounds.
/// `MIMALLOC_PURGE_DELAY` in the environment (milliseconds) still sets mimalloc's own choice.
fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    // SAFETY: mi_option_set only stores the option's value; any option and value may be set at
    // any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// Large parameter studies of iterative learning control.
#[derive(Debug, Parser)]
#[command(name = "ilc-sweep", version, about, long_about = None)]
#[command(
    after_help = "Exit codes: 0 ok, 2 bad study or usage, 3 interrupted (finished jobs committed), \
4 some jobs could not run, 5 collect: results incomplete (rerun commands printed), 74 output I/O error, \
70 internal error."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate study files; print every problem as file:line:col: field: message.
    Check(cmd::check::Args),
    /// Show what a study expands to: jobs, trials, operators, memory and run-time estimates.
    Plan(cmd::plan::Args),
    /// Run a study (or one shard) into a Parquet results folder; resumes what was committed.
    Run(cmd::run::Args),
    /// Summarise a results folder: outcomes, the theorem's condition, bound violations; first checks
    /// that every committed part file (jobs, curves, signals) has its recorded size and rows.
    Summary(cmd::summary::Args),
    /// Write sbatch scripts that run a study as a Slurm job array (one task per shard, one results folder).
    Slurm(cmd::slurm::Args),
    /// Check a Slurm run's results against the plan; print reruns of missing shards or write _SUCCESS.
    Collect(cmd::collect::Args),
    /// Show per-shard progress of a Slurm run (committed jobs, queue state).
    Status(cmd::status::Args),
}

fn main() -> ExitCode {
    keep_freed_memory();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // --help and --version are not errors
            let code = if e.use_stderr() {
                Exit::BadInput
            } else {
                Exit::Ok
            };
            let _ = e.print();
            return code.into();
        }
    };
    let result = match cli.command {
        Command::Check(a) => cmd::check::run(a),
        Command::Plan(a) => cmd::plan::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Summary(a) => cmd::summary::run(a),
        Command::Slurm(a) => cmd::slurm::run(a),
        Command::Collect(a) => cmd::collect::run(a),
        Command::Status(a) => cmd::status::run(a),
    };
    match result {
        Ok(code) => code.into(),
        Err(err) => {
            eprintln!("{}", render(&err));
            classify(&err).into()
        }
    }
}

/// The error and its causes, one per line (a study's diagnostics are already one per line).
fn render(err: &anyhow::Error) -> String {
    let mut out = err.to_string();
    for cause in err.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str("\n  caused by: ");
            out.push_str(&c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn purge_delay() -> std::os::raw::c_long {
        // SAFETY: mi_option_get only reads the option's value.
        unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) }
    }

    /// The purge delay is switched off, unless `MIMALLOC_PURGE_DELAY` asks for mimalloc's own
    /// choice. (One test: both halves change this process's environment and allocator.)
    #[test]
    fn freed_memory_is_kept_unless_the_environment_says_otherwise() {
        let before = purge_delay();
        assert_ne!(before, -1, "mimalloc's default keeps nothing");
        // SAFETY: no other test of this binary reads or writes the environment.
        unsafe { std::env::set_var("MIMALLOC_PURGE_DELAY", "1000") };
        keep_freed_memory();
        assert_eq!(purge_delay(), before);
        // SAFETY: as above.
        unsafe { std::env::remove_var("MIMALLOC_PURGE_DELAY") };
        keep_freed_memory();
        assert_eq!(purge_delay(), -1);
    }
}
