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
