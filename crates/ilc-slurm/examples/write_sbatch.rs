//! Writes the sbatch scripts for a study without the ilc-sweep CLI, for the localhost-Slurm harness
//! (tests/slurm/smoke.sh) and for trying the library by hand:
//!
//!     cargo run -p ilc-slurm --example write_sbatch -- STUDY OUT BINARY SHARDS \
//!         [--max-array-size N|cluster] [--throttle K] [--cpus-per-task C] [--time T] [--signal-lead S]
//!         [--resubmit SHARDS] [--queue]
//!
//! Prints the paths written, one a line (the submit script last); with `--resubmit 3,7-9` writes nothing
//! and prints the `sbatch --array=...` commands that rerun those (0-based, global) shards instead; with
//! `--queue` writes nothing and prints `SHARD STATE REASON ARRAY_JOB_ID` for each of the plan's shards in
//! `squeue --me`.

use std::process::ExitCode;

use ilc_slurm::{
    query_max_array_size, query_queue, render, ArrayList, MaxArraySizeSource, SbatchOptions,
    TimeLimit,
};

fn parse_u32(flag: &str, v: Option<String>) -> Result<u32, String> {
    let v = v.ok_or(format!("{flag} needs a value"))?;
    v.parse()
        .map_err(|_| format!("{flag} '{v}': not a whole number"))
}

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let usage =
        "usage: write_sbatch STUDY OUT BINARY SHARDS [--max-array-size N|cluster] [--throttle K] \
                 [--cpus-per-task C] [--time T] [--signal-lead S] [--resubmit SHARDS] [--queue]";
    let study = args.next().ok_or(usage)?;
    let out = args.next().ok_or(usage)?;
    let binary = args.next().ok_or(usage)?;
    let shards = parse_u32("SHARDS", args.next())?;
    let mut opts = SbatchOptions::new(study, out, binary, shards);
    let mut resubmit = None;
    let mut queue = false;
    while let Some(flag) = args.next() {
        match flag.as_str() {
            "--max-array-size" => {
                let v = args.next().ok_or("--max-array-size needs a value")?;
                opts.max_array_size = if v == "cluster" {
                    let m = query_max_array_size().map_err(|e| e.to_string())?;
                    Some((
                        m.ok_or("scontrol is not installed or printed no MaxArraySize")?,
                        MaxArraySizeSource::Cluster,
                    ))
                } else {
                    Some((
                        parse_u32("--max-array-size", Some(v))?,
                        MaxArraySizeSource::User,
                    ))
                };
            }
            "--throttle" => opts.throttle = Some(parse_u32("--throttle", args.next())?),
            "--cpus-per-task" => opts.cpus_per_task = parse_u32("--cpus-per-task", args.next())?,
            "--signal-lead" => opts.signal_lead_secs = parse_u32("--signal-lead", args.next())?,
            "--time" => {
                let v = args.next().ok_or("--time needs a value")?;
                opts.time = Some(TimeLimit::parse(&v).map_err(|e| e.to_string())?);
            }
            "--resubmit" => {
                let v = args.next().ok_or("--resubmit needs a list of shards")?;
                resubmit = Some(ArrayList::parse(&v).map_err(|e| e.to_string())?);
            }
            "--queue" => queue = true,
            other => return Err(format!("unknown argument '{other}'\n{usage}")),
        }
    }
    let plan = render(&opts).map_err(|e| e.to_string())?;
    if queue {
        let tasks = query_queue().map_err(|e| e.to_string())?;
        for (shard, t) in plan.queued_shards(&tasks) {
            println!("{shard} {} {} {}", t.state, t.reason, t.array_job_id);
        }
        return Ok(());
    }
    if let Some(shards) = resubmit {
        for cmd in plan
            .resubmit_commands(shards.ids())
            .map_err(|e| e.to_string())?
        {
            println!("{cmd}");
        }
        return Ok(());
    }
    for p in plan.write().map_err(|e| e.to_string())? {
        println!("{}", p.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("write_sbatch: {e}");
            ExitCode::from(2)
        }
    }
}
