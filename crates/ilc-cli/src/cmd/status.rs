//! `ilc-sweep status DIR`: per-shard progress of a results folder filled by a Slurm job array (planned
//! and committed jobs of each shard), with each shard's queue state from `squeue` when available.

use std::path::PathBuf;

use ilc_slurm::{query_queue, ShardState};

use crate::cmd::collect::{collect_state, results_dir, SUCCESS_FILE};
use crate::exit::Exit;

/// Arguments of `status`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A results folder set up by `ilc-sweep slurm`.
    #[arg(value_name = "DIR")]
    dir: PathBuf,
}

/// Prints the progress.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    let dir = results_dir(&args.dir)?;
    let c = collect_state(&dir)?;
    let (planned, done) = c.coverage.totals();
    let queue = query_queue();
    let queued = match &queue {
        Ok(tasks) => c.plan.queued_shards(tasks),
        Err(_) => Default::default(),
    };
    println!(
        "{}: {done}/{planned} jobs committed ({:.1}%), {} shards{}",
        dir.display(),
        100.0 * done as f64 / (planned.max(1) as f64),
        c.plan.options.shards,
        if dir.join(SUCCESS_FILE).exists() {
            ", collected (_SUCCESS)"
        } else {
            ""
        }
    );
    if let Err(e) = &queue {
        println!("queue: unavailable ({e})");
    }
    println!("shard  planned     done  state      queue");
    for p in &c.coverage.shards {
        let state = match p.state() {
            ShardState::Complete => "complete",
            ShardState::Partial => "partial",
            ShardState::NotStarted => "waiting",
        };
        let q = queued.get(&p.shard).map_or("-".to_string(), |t| {
            format!("{} job {}", t.state, t.array_job_id)
        });
        println!(
            "{:>5}  {:>7}  {:>7}  {:<9}  {q}",
            p.shard, p.planned, p.done, state
        );
    }
    let writers: Vec<String> = c
        .by_writer
        .iter()
        .map(|(w, n)| format!("{w} {n}"))
        .collect();
    println!(
        "committed by writer: {}",
        if writers.is_empty() {
            "none".into()
        } else {
            writers.join(", ")
        }
    );
    println!("totals: {done}/{planned} jobs committed");
    Ok(Exit::Ok)
}
