//! `ilc-sweep plan STUDY [--json] [--shard i/n|auto]`: what a study expands to.

use std::path::PathBuf;

use anyhow::Context;
use ilc_engine::PlanEstimate;
use ilc_study::{EstimateBasis, PlanSummary, ShardSpec, Study};

use crate::exit::{Exit, UsageError};

/// Arguments of `plan`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The study file (TOML).
    #[arg(value_name = "STUDY")]
    study: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Summarise one shard: `i/n` (jobs whose key is i mod n) or `auto` (from
    /// SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT or MIN/MAX). Walks every job key.
    #[arg(long, value_name = "i/n|auto")]
    shard: Option<ShardSpec>,
    /// Worker threads assumed by the estimates (default: available cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Sustained GFLOP/s of one thread assumed by the "dense flops" line.
    #[arg(long, default_value_t = 1.0)]
    gflops: f64,
}

/// The JSON object `plan --json` prints: the study's summary and the engine's estimate.
#[derive(serde::Serialize)]
struct Report<'a> {
    #[serde(flatten)]
    summary: &'a PlanSummary,
    /// Expected seconds on `basis.threads` threads from the engine's cost model (the kernel it
    /// will pick, every job running all trials).
    engine_estimate_seconds: f64,
    /// Jobs per kernel the engine will run them on.
    kernel_jobs: std::collections::BTreeMap<&'static str, f64>,
    /// Peak memory on `basis.threads` threads with the kernels the engine picks (each thread
    /// holding the largest operator as built for its kernel, the kernel's buffers and a job
    /// workspace). `memory_estimate_bytes` is the same on the dense lifted kernel throughout.
    engine_memory_estimate_bytes: u64,
    /// The largest operator as built for the kernel the engine picks.
    engine_largest_operator_bytes: u64,
    /// Every distinct operator together, each as built for its kernel.
    engine_all_operators_bytes: u64,
}

/// Prints the plan summary.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    if !(args.gflops.is_finite() && args.gflops > 0.0) {
        return Err(UsageError(format!(
            "--gflops must be a positive number, got {}",
            args.gflops
        ))
        .into());
    }
    crate::cmd::check_threads(args.threads)?;
    let study = Study::from_file(&args.study)?;
    let shard = args.shard.map(ShardSpec::resolve_from_env).transpose()?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let summary = study.summary(
        shard,
        EstimateBasis {
            threads,
            gflops_per_thread: args.gflops,
        },
    )?;
    let estimate = ilc_engine::plan_estimate(&study, shard)?;
    if args.json {
        let report = Report {
            summary: &summary,
            engine_estimate_seconds: estimate.seconds(threads),
            kernel_jobs: estimate
                .jobs_by_kernel
                .iter()
                .map(|&(k, n)| (k.name(), n))
                .collect(),
            engine_memory_estimate_bytes: estimate
                .memory_bytes(threads, summary.job_workspace_bytes as f64)
                as u64,
            engine_largest_operator_bytes: estimate.largest_operator_bytes as u64,
            engine_all_operators_bytes: estimate.all_operators_bytes as u64,
        };
        println!(
            "{}",
            serde_json::to_string(&report).context("serialising the plan")?
        );
    } else {
        print!("{}", text(&summary, &estimate));
    }
    Ok(Exit::Ok)
}

fn bytes(b: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

fn duration(s: f64) -> String {
    if s < 1e-3 {
        "< 1 ms".to_string()
    } else if s < 1.0 {
        format!("{:.0} ms", s * 1e3)
    } else if s < 120.0 {
        format!("{s:.1} s")
    } else if s < 7200.0 {
        format!("{:.1} min", s / 60.0)
    } else if s < 172_800.0 {
        format!("{:.1} h", s / 3600.0)
    } else {
        format!("{:.1} days", s / 86400.0)
    }
}

fn text(s: &PlanSummary, e: &PlanEstimate) -> String {
    let mut o = String::new();
    let shard = s
        .shard
        .as_ref()
        .map_or(String::new(), |sh| format!(" (shard {sh})"));
    o.push_str(&format!("study {}{shard}\n", s.study));
    o.push_str(&format!(
        "  jobs            {}  = {} plant case(s) x {} reference(s) x {} gain point(s) x {} replicate(s){}\n",
        s.jobs,
        s.plant_cases,
        s.references,
        s.gain_points,
        s.replicates,
        if s.shard.is_some() { ", this shard only" } else { "" }
    ));
    o.push_str(&format!(
        "  trials at most  {}  ({} per job)\n",
        s.max_trials, s.max_trials_per_job
    ));
    o.push_str(&format!(
        "  operators       {}{}  distinct lifted operators (plant case x K2)\n",
        if s.operators_exact { "" } else { "<= " },
        s.operators
    ));
    let kernel_buffers = if e.largest_kernel_bytes >= 1024.0 {
        format!(" + {} kernel buffers", bytes(e.largest_kernel_bytes as u64))
    } else {
        String::new()
    };
    o.push_str(&format!(
        "  memory          {}  ({} thread(s) x ({} largest operator{kernel_buffers} + {} job workspace), on the kernels below; all operators together {})\n",
        bytes(e.memory_bytes(s.basis.threads, s.job_workspace_bytes as f64) as u64),
        s.basis.threads,
        bytes(e.largest_operator_bytes as u64),
        bytes(s.job_workspace_bytes),
        bytes(e.all_operators_bytes.min(u64::MAX as f64) as u64)
    ));
    let kernels: Vec<String> = e
        .jobs_by_kernel
        .iter()
        .map(|(k, n)| format!("{} for {n:.0} jobs", k.name()))
        .collect();
    o.push_str(&format!(
        "  run time        ~ {}  (the engine's cost model on {} thread(s): {}; every job running all trials)\n",
        duration(e.seconds(s.basis.threads)),
        s.basis.threads,
        if kernels.is_empty() { "no jobs".to_string() } else { kernels.join(", ") }
    ));
    o.push_str(&format!(
        "  dense flops     <= {}  ({:.3e} flops at {} GFLOP/s x {} thread(s): the arithmetic alone on the dense lifted kernel, every job running all trials; its memory {})\n",
        duration(s.runtime_estimate_seconds),
        s.flops_estimate,
        s.basis.gflops_per_thread,
        s.basis.threads,
        bytes(s.memory_estimate_bytes)
    ));
    o
}
